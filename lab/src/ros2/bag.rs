//! `didsee bag`: one pass over a recording that copies every message and adds, per colour /
//! depth pair, the completed depth, its point cloud and (asked for) the class image.
//!
//! The output is written to `OUT.partial` and renamed when finished, so OUT is either absent
//! or a complete, readable MCAP file, also when the input is damaged part-way or the daemon
//! goes away: it then holds everything before that point. An OUT from before is removed
//! once the run has started (after the input and the topics have been checked).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mcap::{Compression, WriteOptions};

use super::complete::{Completer, FrameFailure, RequestSettings};
use super::image::{self, ColourFrame, DepthFrame};
use super::msgs::{self, CameraInfo, Header};
use super::output::{self, CompletedFrame, Out};
use super::pairing::Pairer;
use super::topics::{self, namespace, Plan, TopicChoice};
use crate::error::PathContext;
use crate::LabError;

/// Everything `didsee bag` is told.
#[derive(Debug, Clone)]
pub struct BagOptions {
    /// An `.mcap` file or a rosbag2 folder.
    pub input: PathBuf,
    pub out: PathBuf,
    pub topics: TopicChoice,
    /// Output topic names; default: beside the depth topic (see [`OutputTopics`]).
    pub completed_topic: Option<String>,
    pub points_topic: Option<String>,
    pub classes_topic: Option<String>,
    /// Largest stamp difference of a colour / depth pair.
    pub tolerance: Duration,
    pub settings: RequestSettings,
    /// Write a PointCloud2 per frame (needs a CameraInfo topic).
    pub points: bool,
    /// Chunk compression of the output (`None`: uncompressed, the fastest).
    pub compression: Option<Compression>,
}

/// The topics `didsee bag` adds.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTopics {
    /// `sensor_msgs/msg/Image`, `32FC1` metres: `NS/completed` for depth topic `NS/NAME`, so
    /// that `NS/camera_info` describes it, as image viewers expect.
    pub completed: String,
    /// `sensor_msgs/msg/PointCloud2`: `NS/completed/points`.
    pub points: Option<String>,
    /// `sensor_msgs/msg/Image`, `mono8`: `NS/completed/classes`.
    pub classes: Option<String>,
}

impl OutputTopics {
    fn new(plan: &Plan, o: &BagOptions) -> Self {
        let completed = o
            .completed_topic
            .clone()
            .unwrap_or_else(|| format!("{}/completed", namespace(&plan.depth)));
        let points = (o.points && plan.camera_info.is_some()).then(|| {
            o.points_topic
                .clone()
                .unwrap_or_else(|| format!("{completed}/points"))
        });
        let classes = o.settings.semantic.then(|| {
            o.classes_topic
                .clone()
                .unwrap_or_else(|| format!("{completed}/classes"))
        });
        Self {
            completed,
            points,
            classes,
        }
    }

    fn all(&self) -> impl Iterator<Item = &String> {
        std::iter::once(&self.completed)
            .chain(self.points.as_ref())
            .chain(self.classes.as_ref())
    }
}

/// What one run did.
#[derive(Debug, Clone)]
pub struct BagSummary {
    pub out: PathBuf,
    pub plan: Plan,
    pub topics: OutputTopics,
    pub completer: String,
    /// Input messages read (and copied).
    pub messages: u64,
    pub colour_frames: u64,
    pub depth_frames: u64,
    pub paired: u64,
    pub completed: u64,
    /// Pairs the completer refused, with the first reason.
    pub failed: u64,
    pub first_failure: Option<String>,
    pub dropped_colour: u64,
    pub dropped_depth: u64,
    /// Median latency of a completion.
    pub p50: Option<Duration>,
    /// All completions together: the rest of `elapsed` is the bag's own reading and writing.
    pub completing: Duration,
    pub elapsed: Duration,
    /// Why the run stopped before the end of the input (damaged input, completer gone).
    pub stopped: Option<String>,
    /// Pairs that came before any CameraInfo (written without a point cloud).
    pub without_intrinsics: u64,
}

impl BagSummary {
    /// The lines printed at the end of a run.
    pub fn report(&self) -> String {
        let p50 = self
            .p50
            .map_or("-".into(), |d| format!("{:.1} ms", d.as_secs_f64() * 1e3));
        let mut s = format!(
            "{}: {} messages copied; colour {} / depth {} frames, paired {}, completed {} by \
             {} (p50 {p50}), dropped {} colour and {} depth without a partner",
            self.out.display(),
            self.messages,
            self.colour_frames,
            self.depth_frames,
            self.paired,
            self.completed,
            self.completer,
            self.dropped_colour,
            self.dropped_depth
        );
        s += &format!(
            "; {:.2} s, of which completing {:.2} s\nwrote {}",
            self.elapsed.as_secs_f64(),
            self.completing.as_secs_f64(),
            self.topics.completed
        );
        for t in self.topics.points.iter().chain(&self.topics.classes) {
            s += &format!(", {t}");
        }
        if self.without_intrinsics > 0 {
            s += &format!(
                "\n{} frames came before the first CameraInfo on {} and have no point cloud",
                self.without_intrinsics,
                self.plan.camera_info.as_deref().unwrap_or("-")
            );
        }
        if self.failed > 0 {
            s += &format!(
                "\n{} pairs were not completed; the first: {}",
                self.failed,
                self.first_failure.as_deref().unwrap_or("-")
            );
        }
        s
    }
}

/// A frame waiting for its partner: its message bytes and when it was logged.
struct Waiting {
    log_time: u64,
    data: Arc<Vec<u8>>,
}

/// Frames in flight between the reading side and the writer: bounds memory.
const WRITE_QUEUE: usize = 8;

fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    out.with_file_name(name)
}

/// Runs `didsee bag`. `Err` only when nothing could be written (no input, no pairable topics,
/// an unwritable OUT); a run that stops part-way returns its summary with `stopped` set.
pub fn run(o: &BagOptions, completer: &mut Completer) -> Result<BagSummary, LabError> {
    let t0 = Instant::now();
    let files = topics::input_files(&o.input)?;
    let same = |f: &PathBuf| {
        let canon = |p: &Path| std::fs::canonicalize(p).ok();
        canon(f).is_some() && canon(f) == canon(&o.out)
    };
    if files.iter().any(same) {
        return Err(LabError::Options(format!(
            "--out {} is the input recording: write the completed one to another file",
            o.out.display()
        )));
    }
    let scan = topics::scan(&files)?;
    let plan = topics::plan(&scan, &o.topics).map_err(|e| match e {
        LabError::Options(m) => LabError::Options(format!("{}: {m}", o.input.display())),
        e => e,
    })?;
    let out_topics = OutputTopics::new(&plan, o);
    if let Some(t) = out_topics
        .all()
        .find(|t| scan.topics.iter().any(|s| &&s.topic == t))
    {
        return Err(LabError::Options(format!(
            "output topic {t} is already in the recording: choose others with \
             --completed-topic / --points-topic / --classes-topic"
        )));
    }
    // The output's Image schema is the recording's own, when it has one.
    let image_schema = scan
        .get(&plan.depth)
        .map(|t| t.schema_data.clone())
        .filter(|d| !d.is_empty())
        .unwrap_or_else(|| msgs::image_schema().into_bytes());
    let tmp = partial_path(&o.out);
    let file = File::create(&tmp).at(&tmp)?;
    let wfail = |e: mcap::McapError| LabError::write(&tmp, e);
    let w = WriteOptions::new()
        .profile("ros2")
        .library(concat!("didsee ", env!("CARGO_PKG_VERSION")))
        .compression(o.compression)
        // Each chunk carries its own CRC; a second one over the whole data section would
        // read every byte again.
        .calculate_data_section_crc(false)
        .create(BufWriter::with_capacity(8 << 20, file))
        .map_err(wfail)?;
    let mut run = Run {
        o,
        plan: &plan,
        completer,
        pairer: Pairer::new(o.tolerance.as_nanos().min(i64::MAX as u128) as i64),
        camera_info: None,
        latencies: Vec::new(),
        summary: BagSummary {
            out: o.out.clone(),
            plan: plan.clone(),
            topics: out_topics.clone(),
            completer: String::new(),
            messages: 0,
            colour_frames: 0,
            depth_frames: 0,
            paired: 0,
            completed: 0,
            failed: 0,
            first_failure: None,
            dropped_colour: 0,
            dropped_depth: 0,
            p50: None,
            completing: Duration::ZERO,
            elapsed: Duration::ZERO,
            stopped: None,
            without_intrinsics: 0,
        },
    };
    run.summary.completer = run.completer.describe();
    let pb = crate::train::run::progress(scan.messages, 0, "bag", "messages");
    let (tx, rx) = sync_channel(WRITE_QUEUE);
    let written = std::thread::scope(|s| {
        // A previous OUT is removed while the run goes on: freeing a large file on ext4
        // waits on the journal (0.4 s for 768 MB), and renaming over it is slower still
        // (the rename first flushes the new file: ext4's `auto_da_alloc`).
        let old = o
            .out
            .is_file()
            .then(|| s.spawn(|| std::fs::remove_file(&o.out)));
        let writer = s.spawn(|| output::write_all(rx, w, &out_topics, &image_schema));
        let read = run.messages(&files, &tx, &pb);
        drop(tx);
        let written = writer
            .join()
            .unwrap_or_else(|_| Err(mcap::McapError::AttemptedWriteAfterFailure));
        if let Some(Ok(Err(e))) = old.map(|t| t.join()) {
            tracing::warn!("could not remove the old {}: {e}", o.out.display());
        }
        read.and(written.map_err(wfail))
    });
    pb.finish_and_clear();
    let w = match written {
        Ok(w) => w,
        Err(e) => {
            // The output could not be written: nothing usable is left.
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let (dc, dd) = run.pairer.finish();
    run.summary.dropped_colour = dc;
    run.summary.dropped_depth = dd;
    if run.summary.stopped.is_none() {
        run.summary.stopped = scan.damage.clone();
    }
    let mut inner = w.into_inner();
    inner.flush().at(&tmp)?;
    drop(inner);
    std::fs::rename(&tmp, &o.out).at(&o.out)?;
    let mut lat = std::mem::take(&mut run.latencies);
    lat.sort();
    run.summary.p50 = lat.get(lat.len() / 2).copied();
    run.summary.completing = lat.iter().sum();
    run.summary.elapsed = t0.elapsed();
    Ok(run.summary)
}

struct Run<'a> {
    o: &'a BagOptions,
    plan: &'a Plan,
    completer: &'a mut Completer,
    pairer: Pairer<Waiting, Waiting>,
    camera_info: Option<CameraInfo>,
    latencies: Vec<Duration>,
    summary: BagSummary,
}

impl Run<'_> {
    /// Reads, pairs and completes every message, handing them to the writer in output
    /// order. Stops early (with `Ok`) at damaged input or when the writer has failed (its
    /// own result says why).
    fn messages(
        &mut self,
        files: &[PathBuf],
        tx: &SyncSender<Out>,
        pb: &indicatif::ProgressBar,
    ) -> Result<(), LabError> {
        for (file, path) in files.iter().enumerate() {
            for m in topics::reader(path)? {
                let Ok(m) = m else {
                    // Reported from the scan, which met the same damage.
                    return Ok(());
                };
                self.summary.messages += 1;
                pb.inc(1);
                let topic = m.channel.topic.as_str();
                let is_info = Some(topic) == self.plan.camera_info.as_deref();
                let is_colour = topic == self.plan.colour;
                let is_depth = topic == self.plan.depth;
                if is_info {
                    if let Ok(info) = msgs::decode::<CameraInfo>(&m.data) {
                        self.camera_info = Some(info);
                    }
                }
                let data = Arc::new(m.data.into_owned());
                let frame = if is_colour || is_depth {
                    match msgs::decode::<Header>(&data) {
                        Ok(h) => Some((
                            h.stamp.as_nanos(),
                            Waiting {
                                log_time: m.log_time,
                                data: Arc::clone(&data),
                            },
                        )),
                        Err(e) => {
                            self.fail(format!("{topic}: unreadable header ({e})"));
                            None
                        }
                    }
                } else {
                    None
                };
                let copy = Out::Copy {
                    file,
                    channel: Arc::clone(&m.channel),
                    sequence: m.sequence,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                    data,
                };
                if tx.send(copy).is_err() {
                    return Ok(());
                }
                let Some((stamp, waiting)) = frame else {
                    continue;
                };
                let pair = if is_colour {
                    self.summary.colour_frames += 1;
                    self.pairer.push_colour(stamp, waiting)
                } else {
                    self.summary.depth_frames += 1;
                    self.pairer.push_depth(stamp, waiting)
                };
                if let Some((c, d)) = pair {
                    self.summary.paired += 1;
                    if !self.pair(&c, &d, tx) {
                        return Ok(());
                    }
                }
            }
        }
        Ok(())
    }

    fn fail(&mut self, why: String) {
        self.summary.failed += 1;
        if self.summary.first_failure.is_none() {
            tracing::warn!("{why}");
            self.summary.first_failure = Some(why);
        }
    }

    /// Completes one pair and hands its result to the writer; `false` when the completer or
    /// the writer is gone.
    fn pair(&mut self, c: &Waiting, d: &Waiting, tx: &SyncSender<Out>) -> bool {
        let frames = (|| -> Result<(ColourFrame, DepthFrame, Header), String> {
            let ci = topics::decode_image(&c.data, &self.plan.colour)?;
            let di = topics::decode_image(&d.data, &self.plan.depth)?;
            let colour =
                image::colour_frame(&ci).map_err(|e| format!("{}: {e}", self.plan.colour))?;
            let depth = image::depth_frame(&di).map_err(|e| format!("{}: {e}", self.plan.depth))?;
            if (colour.width, colour.height) != (depth.width, depth.height) {
                return Err(format!(
                    "depth {} is {}x{} but colour {} is {}x{}: depth must be aligned to colour",
                    self.plan.depth,
                    depth.width,
                    depth.height,
                    self.plan.colour,
                    colour.width,
                    colour.height
                ));
            }
            Ok((colour, depth, di.header))
        })();
        let (colour, depth, header) = match frames {
            Ok(f) => f,
            Err(why) => {
                self.fail(why);
                return true;
            }
        };
        let done = match self.completer.complete(&colour, &depth, &self.o.settings) {
            Ok(done) => done,
            Err(FrameFailure::Skipped(why)) => {
                let t = header.stamp;
                self.fail(format!("stamp {}.{:09}: {why}", t.sec, t.nanosec));
                return true;
            }
            Err(FrameFailure::Fatal(why)) => {
                self.summary.stopped = Some(format!(
                    "{} stopped answering: {why}",
                    self.summary.completer
                ));
                return false;
            }
        };
        self.latencies.push(done.latency);
        self.summary.completed += 1;
        let (width, height) = (depth.width, depth.height);
        let cloud = match (&self.summary.topics.points, &self.camera_info) {
            (None, _) => None,
            (Some(_), Some(info)) => {
                image::intrinsics(info, width, height).map(|k| (k, colour.bytes, colour.bgr))
            }
            (Some(_), None) => None,
        };
        if self.summary.topics.points.is_some() && cloud.is_none() {
            self.summary.without_intrinsics += 1;
        }
        let frame = CompletedFrame {
            header,
            time: c.log_time.max(d.log_time),
            width,
            height,
            depth_m: done.depth_m,
            class_map: done.class_map,
            cloud,
        };
        tx.send(Out::Frame(Box::new(frame))).is_ok()
    }
}
