//! `didsee bench`: the transport ([`transport`], against the same copies in one process and a
//! Unix-domain socket, [`unix_socket`]), the model's stages ([`model`]) and round trips through
//! a daemon with a real backend ([`daemon`]). Shared here: the synthetic frame, percentiles,
//! the result rows and starting the daemon.

mod daemon;
mod model;
mod transport;
mod unix_socket;

use std::mem::MaybeUninit;
use std::time::Duration;

use anyhow::Result;
use clap::{Args, Subcommand};

use super::DaemonChild;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// No-op round trip: iceoryx2 daemon vs in-process copies vs Unix socket.
    Transport(TransportArgs),
    /// The DidSee model's time per stage (encode, UNet, decode) and per request.
    Model(model::ModelArgs),
    /// Round trips through a daemon running a real backend (default: the embedded model).
    Daemon(DaemonArgs),
}

#[derive(Args, Debug)]
pub struct DaemonArgs {
    /// Backend the daemon runs.
    #[arg(long, default_value = "didsee")]
    pub backend: String,
    /// Model folder for --backend didsee (default: the embedded model).
    #[arg(long)]
    pub model: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Measured requests (after 3 warm-up ones).
    #[arg(long, default_value_t = 30)]
    pub requests: usize,
    /// Also ask for the class map (decodes the semantic half too).
    #[arg(long)]
    pub semantic: bool,
}

#[derive(Args, Debug)]
pub struct TransportArgs {
    /// Concurrent clients (repeatable); default 1 and 4.
    #[arg(long)]
    pub clients: Vec<usize>,
    /// Frame width (pair with --height, repeatable); default 640x480 and 1280x720.
    #[arg(long)]
    pub width: Vec<u32>,
    #[arg(long)]
    pub height: Vec<u32>,
    /// Measured round trips per client (after 20 warm-up ones).
    #[arg(long, default_value_t = 300)]
    pub requests: usize,
    /// The daemon's and the clients' poll window before they sleep, microseconds (`serve
    /// --spin-us`, `ClientOptions::spin`).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(0..=100_000))]
    pub spin_us: u64,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Transport(a) => transport::run(a),
        BenchCommand::Model(a) => model::run(a),
        BenchCommand::Daemon(a) => daemon::run(a),
    }
}

pub(super) struct Row {
    pub case: &'static str,
    pub clients: usize,
    pub size: String,
    pub p50_us: f64,
    pub p99_us: f64,
    pub per_s: f64,
    /// Daemon-side time (preprocess + model + postprocess) p50, for the iceoryx2 rows.
    pub daemon_p50_us: Option<f64>,
}

pub(super) fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

pub(super) fn row(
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
pub(super) fn frame_data(w: u32, h: u32) -> (Vec<u8>, Vec<u16>) {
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

pub(super) fn start_daemon(service: &str, max_clients: usize, spin_us: u64) -> Result<DaemonChild> {
    let args = ["--backend", "noop", "--spin-us", &spin_us.to_string()].map(String::from);
    start_daemon_with(service, max_clients, &args)
}

pub(super) fn start_daemon_with(
    service: &str,
    max_clients: usize,
    extra: &[String],
) -> Result<DaemonChild> {
    let mut args = vec!["--service".to_string(), service.to_string()];
    args.extend_from_slice(extra);
    args.extend(["--max-clients".to_string(), max_clients.to_string()]);
    DaemonChild::start(&args, Some("warn"), Duration::from_secs(120))
}

/// Reads every value of the answer, as a caller would.
pub(super) fn checksum(depth_m: &[f32]) -> u32 {
    // Integer adds of the bit patterns: a full read at memory speed, no float latency chain.
    bytemuck::cast_slice::<f32, u32>(depth_m)
        .iter()
        .fold(0u32, |a, &b| a.wrapping_add(b))
}

/// # Safety
/// Every byte of `buf` must be initialised.
pub(super) unsafe fn assume_init(buf: &[MaybeUninit<u8>]) -> &[u8] {
    // SAFETY: MaybeUninit<u8> has u8's layout; the caller vouches for initialisation.
    unsafe { &*(buf as *const [MaybeUninit<u8>] as *const [u8]) }
}
