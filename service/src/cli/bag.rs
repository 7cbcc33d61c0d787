//! `didsee bag`: complete the depth of a ROS 2 MCAP recording (docs/ros2.md).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Args;
use didsee_client::{Client, ClientOptions};
use didsee_lab::ros2::{self, topics, BagOptions, Completer, RequestSettings, TopicChoice};
use didsee_proto::DepthRangePreset;

use super::complete::{parse_range, RangeArg};

#[derive(Args, Debug)]
pub struct BagArgs {
    /// The recording: an .mcap file, or a rosbag2 folder holding .mcap files.
    input: PathBuf,
    /// Print the recording's topics and what would be paired, then stop.
    #[arg(long)]
    list: bool,
    /// The output recording (.mcap): every input message, plus the completed topics.
    #[arg(long, required_unless_present = "list")]
    out: Option<PathBuf>,
    /// Complete through the daemon serving this iceoryx2 service (the default,
    /// didsee/depth), unless --backend is given.
    #[arg(long, conflicts_with = "backend")]
    service: Option<String>,
    /// Complete in this process with this backend instead of a daemon: fill, didsee, ...
    #[arg(long)]
    backend: Option<String>,
    /// Model folder for --backend didsee (default: the embedded model).
    #[arg(long, value_name = "DIR", requires = "backend")]
    model: Option<PathBuf>,
    /// Colour topic (sensor_msgs/msg/Image, rgb8 or bgr8); default: the only one.
    #[arg(long)]
    color_topic: Option<String>,
    /// Depth topic (sensor_msgs/msg/Image, 16UC1 millimetres or 32FC1 metres), aligned to
    /// the colour image; default: the only one, or the one named "aligned...".
    #[arg(long)]
    depth_topic: Option<String>,
    /// CameraInfo topic for the point cloud; default: NS/camera_info beside the depth topic,
    /// then beside the colour topic.
    #[arg(long)]
    camera_info_topic: Option<String>,
    /// Completed depth topic (32FC1 metres); default: NS/completed beside the depth topic.
    #[arg(long)]
    completed_topic: Option<String>,
    /// Point cloud topic; default: COMPLETED/points.
    #[arg(long)]
    points_topic: Option<String>,
    /// Class image topic (mono8, with --semantic); default: COMPLETED/classes.
    #[arg(long)]
    classes_topic: Option<String>,
    /// Largest header-stamp difference of a colour / depth pair, milliseconds.
    #[arg(long, default_value_t = 10.0)]
    pair_tolerance_ms: f64,
    /// Depth range: auto (default: from each frame's own depth), a preset (transcg,
    /// clearpose, dreds, std) or "MIN,MAX" metres.
    #[arg(long, value_name = "MIN,MAX|PRESET", allow_hyphen_values = true)]
    range: Option<String>,
    /// Also write the class map as a mono8 image (0 background, 1 diffuse, 2 transparent,
    /// 3 specular).
    #[arg(long)]
    semantic: bool,
    /// fused (default): the sensor's depth where it can be trusted; model: the network's own.
    #[arg(long, default_value = "fused", value_parser = ["fused", "model"])]
    output: String,
    /// Do not write point clouds.
    #[arg(long)]
    no_points: bool,
    /// Chunk compression of the output: none (default, the fastest), zstd, lz4.
    #[arg(long, default_value = "none", value_parser = ["none", "zstd", "lz4"])]
    compression: String,
    /// Seconds to wait for each daemon answer.
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
}

pub fn run(a: BagArgs) -> Result<()> {
    let choice = TopicChoice {
        colour: a.color_topic.clone(),
        depth: a.depth_topic.clone(),
        camera_info: a.camera_info_topic.clone(),
    };
    if a.list {
        let files = topics::input_files(&a.input)?;
        let scan = topics::scan(&files)?;
        print!("{}", topics::listing(&scan, &topics::plan(&scan, &choice)));
        return Ok(());
    }
    let Some(out) = a.out.clone() else {
        bail!("--out: required (the output .mcap file)");
    };
    if !(a.pair_tolerance_ms.is_finite() && a.pair_tolerance_ms >= 0.0) {
        bail!(
            "--pair-tolerance-ms {}: must be a number of milliseconds >= 0",
            a.pair_tolerance_ms
        );
    }
    if !(a.timeout.is_finite() && a.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a positive number of seconds",
            a.timeout
        );
    }
    let mut settings = RequestSettings {
        semantic: a.semantic,
        model_only: a.output == "model",
        ..Default::default()
    };
    if let Some(r) = &a.range {
        match parse_range(r)? {
            RangeArg::Preset(p) => settings.preset = p,
            RangeArg::Metres(r) => {
                settings.preset = DepthRangePreset::Explicit;
                settings.range = Some(r);
            }
        }
    }
    let mut completer = match &a.backend {
        Some(name) => {
            let spec = didsee_backends::BackendSpec {
                name: name.clone(),
                model: a.model.clone(),
                ..Default::default()
            };
            Completer::in_process(didsee_backends::build(&spec)?)
        }
        None => {
            let service = a
                .service
                .clone()
                .unwrap_or_else(|| didsee_proto::DEFAULT_SERVICE.to_string());
            let options = ClientOptions {
                timeout: Duration::from_secs_f64(a.timeout),
                ..Default::default()
            };
            Completer::daemon(Client::connect_with(&service, options)?)
        }
    };
    let options = BagOptions {
        input: a.input.clone(),
        out,
        topics: choice,
        completed_topic: a.completed_topic,
        points_topic: a.points_topic,
        classes_topic: a.classes_topic,
        tolerance: Duration::from_secs_f64(a.pair_tolerance_ms / 1e3),
        settings,
        points: !a.no_points,
        compression: match a.compression.as_str() {
            "zstd" => Some(ros2::Compression::Zstd),
            "lz4" => Some(ros2::Compression::Lz4),
            _ => None,
        },
    };
    let summary = ros2::run(&options, &mut completer)?;
    println!("{}", summary.report());
    if let Some(why) = &summary.stopped {
        bail!(
            "stopped early: {why}; {} holds the {} frames completed before it",
            summary.out.display(),
            summary.completed
        );
    }
    if summary.paired == 0 {
        bail!(
            "no colour / depth pair within --pair-tolerance-ms {} ({} colour and {} depth \
             frames): check the topics' header stamps, or raise the tolerance",
            a.pair_tolerance_ms,
            summary.colour_frames,
            summary.depth_frames
        );
    }
    if summary.completed == 0 {
        bail!(
            "no frame was completed: {}",
            summary.first_failure.as_deref().unwrap_or("-")
        );
    }
    Ok(())
}
