//! Command-line surface: one module per subcommand.

mod bag;
mod bench;
mod complete;
mod daemon_child;
mod demo;
mod eval;
mod fusion;
mod init;
mod serve;
mod status;
mod synth;
mod train;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use didsee_proto::DEFAULT_SERVICE;

pub(crate) use daemon_child::DaemonChild;

#[derive(Parser, Debug)]
#[command(
    name = "didsee",
    version,
    about = "Depth completion for transparent and shiny objects, served over iceoryx2 shared memory"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the daemon: keep a backend resident and answer clients until SIGINT/SIGTERM.
    Serve(serve::ServeArgs),
    /// Complete one RGB-D frame through a running daemon and write the results.
    Complete(complete::CompleteArgs),
    /// Complete the depth of a ROS 2 MCAP recording: every message copied, plus the completed
    /// depth (32FC1), a point cloud and, with --semantic, the class image per colour / depth
    /// pair (docs/ros2.md).
    Bag(Box<bag::BagArgs>),
    /// Show whether a daemon is up, its backend, clients and counters.
    Status {
        /// iceoryx2 service name of the daemon.
        #[arg(long, default_value = DEFAULT_SERVICE)]
        service: String,
    },
    /// Evaluate backends on a dataset (TransCG, ClearPose, DREDS, STD, didsee synth's) and
    /// write reports.
    Eval(Box<eval::EvalArgs>),
    /// Write tiny example datasets in the exact TransCG, ClearPose, DREDS and STD layouts and
    /// this project's synthetic one, and a ROS 2 recording (for trying `didsee eval` and
    /// `didsee bag` without the real data).
    EvalExamples {
        /// Output folder (gets transcg/, clearpose/, dreds/, std/, synthetic/, ros2/).
        #[arg(long)]
        out: PathBuf,
    },
    /// Generate a deterministic synthetic RGB-D dataset (tabletop scenes with diffuse,
    /// transparent and specular objects, a simulated active-stereo sensor, GT depth and class
    /// maps) in the layout of docs/synthetic.md.
    Synth(synth::SynthArgs),
    /// Train a DidSee UNet with the paper's recipe (t = T-1, one step, x0 = -v, frozen VAE,
    /// L1 depth + 0.1 x L1 semantic, AdamW); checkpoints in the diffusers layout, --resume.
    Train(Box<train::TrainArgs>),
    /// Train the small autoencoder of the embedded model on RGB, depth and palette images.
    TrainVae(Box<train::TrainVaeArgs>),
    /// Train a class refiner for a model folder: a small full-resolution network that reads
    /// the class map off the decoded semantic image and the frame (written to class_refiner/).
    TrainRefiner(Box<train::TrainRefinerArgs>),
    /// Write the mean of several checkpoints of one training run as one model folder
    /// (stochastic weight averaging): each weight averaged, frozen files copied.
    AverageCheckpoints(train::AverageCheckpointsArgs),
    /// Write the embedded model's starting folder: a trained small VAE and a fresh UNet.
    InitSmall(train::InitSmallArgs),
    /// Turn a stock SD2 folder into a DidSee-shaped one (12-channel conv_in, task switcher,
    /// zero-SNR scheduler, stored empty-prompt embedding).
    InitFromSd2(init::InitArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Start a daemon, complete the built-in sample frame from a separate client process,
    /// write the outputs and print where they are.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "didsee-demo")]
        out: PathBuf,
        /// Backend the demo daemon runs (default: the embedded DidSee model).
        #[arg(long, conflicts_with = "service")]
        backend: Option<String>,
        /// Use the daemon already serving this service name instead of starting one.
        #[arg(long)]
        service: Option<String>,
    },
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Serve(a) => serve::run(a),
        Command::Complete(a) => complete::run(a),
        Command::Bag(a) => bag::run(*a),
        Command::Status { service } => status::run(&service),
        Command::Eval(a) => eval::run(*a),
        Command::InitFromSd2(a) => init::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Train(a) => train::train(*a),
        Command::TrainVae(a) => train::train_vae(*a),
        Command::TrainRefiner(a) => train::train_refiner(*a),
        Command::AverageCheckpoints(a) => train::average(a),
        Command::InitSmall(a) => train::init_small(a),
        Command::EvalExamples { out } => eval::write_examples(&out),
        Command::Bench(b) => bench::run(b),
        Command::Demo {
            out,
            backend,
            service,
        } => demo::run(&out, backend.as_deref(), service.as_deref()),
    }
}
