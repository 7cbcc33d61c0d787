//! What a recording holds: one pass over its messages, the image and camera-info topics it
//! found, and which colour, depth and camera-info topics `didsee bag` pairs.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use super::image::{ImageKind, COLOUR_ENCODINGS, DEPTH_ENCODINGS};
use super::msgs::{self, Header, Image};
use crate::error::PathContext;
use crate::LabError;

/// One topic of the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicSummary {
    pub topic: String,
    /// Schema name, e.g. `sensor_msgs/msg/Image`.
    pub schema: String,
    /// The schema's definition text as recorded (`ros2msg`).
    pub schema_data: Vec<u8>,
    pub messages: u64,
    /// Encoding and size of its first image, for image topics.
    pub encoding: Option<String>,
    pub size: Option<(u32, u32)>,
}

impl TopicSummary {
    pub fn kind(&self) -> Option<ImageKind> {
        self.encoding.as_deref().map(ImageKind::of)
    }
}

/// The result of one pass over the recording.
#[derive(Debug, Clone)]
pub struct Scan {
    pub files: Vec<PathBuf>,
    pub topics: Vec<TopicSummary>,
    pub messages: u64,
    /// Where and why reading stopped early (a truncated or damaged file).
    pub damage: Option<String>,
}

impl Scan {
    pub fn get(&self, topic: &str) -> Option<&TopicSummary> {
        self.topics.iter().find(|t| t.topic == topic)
    }
}

/// The MCAP files of `input`: the file itself, or a rosbag2 folder's `*.mcap` in split order
/// (`name_0.mcap`, `name_1.mcap`, ..., `name_10.mcap`).
pub fn input_files(input: &Path) -> Result<Vec<PathBuf>, LabError> {
    if !input.is_dir() {
        std::fs::metadata(input).at(input)?;
        return Ok(vec![input.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(input)
        .at(input)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    if files.is_empty() {
        return Err(LabError::Missing {
            path: input.to_path_buf(),
            what: "a rosbag2 folder with .mcap files (storage 'mcap'; sqlite3 bags: convert \
                   them with `ros2 bag convert`)"
                .into(),
        });
    }
    // Split order: by the number before ".mcap", then by name.
    let split_index = |p: &PathBuf| {
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned());
        let n = stem
            .as_deref()
            .and_then(|s| s.rsplit('_').next())
            .and_then(|n| n.parse::<u64>().ok());
        (n, p.clone())
    };
    files.sort_by_key(split_index);
    Ok(files)
}

/// Opens an MCAP file for streaming (memory grows with the largest chunk, not the file).
pub(crate) fn reader(path: &Path) -> Result<mcap::io::MessageReader<BufReader<File>>, LabError> {
    let f = File::open(path).at(path)?;
    Ok(mcap::io::MessageReader::new(BufReader::with_capacity(
        1 << 20,
        f,
    )))
}

/// Reads the whole recording once and summarises its topics.
pub fn scan(files: &[PathBuf]) -> Result<Scan, LabError> {
    let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
    let mut messages = 0u64;
    let mut damage = None;
    'files: for path in files {
        for m in reader(path)? {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    damage = Some(format!(
                        "{}: unreadable after {messages} messages ({e})",
                        path.display()
                    ));
                    break 'files;
                }
            };
            messages += 1;
            let schema = m.channel.schema.as_ref().map_or("", |s| s.name.as_str());
            let t = topics
                .entry(m.channel.topic.clone())
                .or_insert_with(|| TopicSummary {
                    topic: m.channel.topic.clone(),
                    schema: schema.to_string(),
                    schema_data: m
                        .channel
                        .schema
                        .as_ref()
                        .map_or(Vec::new(), |s| s.data.to_vec()),
                    messages: 0,
                    encoding: None,
                    size: None,
                });
            t.messages += 1;
            if t.encoding.is_none() && schema == msgs::IMAGE {
                if let Ok(img) = msgs::decode::<ImageHead>(&m.data) {
                    t.encoding = Some(img.encoding);
                    t.size = Some((img.width, img.height));
                }
            }
        }
    }
    Ok(Scan {
        files: files.to_vec(),
        topics: topics.into_values().collect(),
        messages,
        damage,
    })
}

/// The leading fields of an Image, to learn its encoding without reading its data.
#[derive(serde::Deserialize)]
struct ImageHead {
    #[allow(dead_code)]
    header: Header,
    height: u32,
    width: u32,
    encoding: String,
}

/// Topics the user named on the command line.
#[derive(Debug, Clone, Default)]
pub struct TopicChoice {
    pub colour: Option<String>,
    pub depth: Option<String>,
    pub camera_info: Option<String>,
}

/// What `didsee bag` pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub colour: String,
    pub depth: String,
    /// `None`: no CameraInfo found, so no point cloud.
    pub camera_info: Option<String>,
}

/// The topic's namespace: `/camera/depth/image_raw` -> `/camera/depth`.
pub fn namespace(topic: &str) -> &str {
    topic.rsplit_once('/').map_or("", |(ns, _)| ns)
}

fn describe_images(scan: &Scan) -> String {
    let images: Vec<String> = scan
        .topics
        .iter()
        .filter_map(|t| match t.schema.as_str() {
            msgs::IMAGE => Some(format!(
                "{} ({})",
                t.topic,
                t.encoding.as_deref().unwrap_or("?")
            )),
            // image_transport's compressed topics: their PNG / JPEG payloads are not decoded.
            "sensor_msgs/msg/CompressedImage" => Some(format!(
                "{} (CompressedImage, not read: record or republish it raw)",
                t.topic
            )),
            _ => None,
        })
        .collect();
    if images.is_empty() {
        "no sensor_msgs/msg/Image topic".into()
    } else {
        format!("image topics {}", images.join(", "))
    }
}

/// Picks one topic of `kind`, or the user's, checking it.
fn pick(
    scan: &Scan,
    kind: ImageKind,
    chosen: Option<&str>,
    flag: &'static str,
) -> Result<String, LabError> {
    let (what, allowed) = match kind {
        ImageKind::Colour => ("colour", COLOUR_ENCODINGS),
        _ => ("depth", DEPTH_ENCODINGS),
    };
    if let Some(topic) = chosen {
        let t = scan.get(topic).ok_or_else(|| LabError::Argument {
            flag,
            value: topic.into(),
            allowed: format!("not in the recording, which has {}", describe_images(scan)),
        })?;
        if t.schema != msgs::IMAGE || t.kind() != Some(kind) {
            return Err(LabError::Argument {
                flag,
                value: topic.into(),
                allowed: format!(
                    "is {} with encoding {}; a {what} topic is a {} with encoding {allowed}",
                    t.schema,
                    t.encoding.as_deref().unwrap_or("(none)"),
                    msgs::IMAGE
                ),
            });
        }
        return Ok(topic.into());
    }
    let found: Vec<&TopicSummary> = scan
        .topics
        .iter()
        .filter(|t| t.schema == msgs::IMAGE && t.kind() == Some(kind))
        .collect();
    // RealSense records depth twice; the one aligned to colour is the one to complete.
    let aligned: Vec<&&TopicSummary> = found
        .iter()
        .filter(|t| t.topic.contains("aligned"))
        .collect();
    match (found.as_slice(), aligned.as_slice()) {
        ([one], _) => Ok(one.topic.clone()),
        (_, [one]) if kind == ImageKind::Depth => Ok(one.topic.clone()),
        ([], _) => Err(LabError::Options(format!(
            "the recording has no {what} topic: {}; didsee needs a {} topic with encoding \
             {allowed}",
            describe_images(scan),
            msgs::IMAGE
        ))),
        (many, _) => Err(LabError::Options(format!(
            "the recording has {} {what} topics ({}): choose one with {flag}",
            many.len(),
            many.iter()
                .map(|t| t.topic.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

/// Chooses the colour, depth and camera-info topics and checks that they fit together.
pub fn plan(scan: &Scan, choice: &TopicChoice) -> Result<Plan, LabError> {
    let depth = pick(
        scan,
        ImageKind::Depth,
        choice.depth.as_deref(),
        "--depth-topic",
    )?;
    let colour = pick(
        scan,
        ImageKind::Colour,
        choice.colour.as_deref(),
        "--color-topic",
    )?;
    let (ds, cs) = (
        scan.get(&depth).and_then(|t| t.size),
        scan.get(&colour).and_then(|t| t.size),
    );
    if let (Some((dw, dh)), Some((cw, ch))) = (ds, cs) {
        if (dw, dh) != (cw, ch) {
            return Err(LabError::Options(format!(
                "depth {depth} is {dw}x{dh} but colour {colour} is {cw}x{ch}: didsee needs \
                 depth aligned to colour (RealSense: align_depth.enable:=true, topic \
                 .../aligned_depth_to_color/image_raw); choose it with --depth-topic"
            )));
        }
    }
    let infos: Vec<&str> = scan
        .topics
        .iter()
        .filter(|t| t.schema == msgs::CAMERA_INFO)
        .map(|t| t.topic.as_str())
        .collect();
    let camera_info = match &choice.camera_info {
        Some(t) if infos.contains(&t.as_str()) => Some(t.clone()),
        Some(t) => {
            return Err(LabError::Argument {
                flag: "--camera-info-topic",
                value: t.clone(),
                allowed: format!(
                    "not a {} topic of the recording (it has: {})",
                    msgs::CAMERA_INFO,
                    if infos.is_empty() {
                        "none".to_string()
                    } else {
                        infos.join(", ")
                    }
                ),
            })
        }
        // The depth's own camera first: depth aligned to colour has the colour's intrinsics
        // and publishes them beside itself.
        None => [namespace(&depth), namespace(&colour)]
            .iter()
            .map(|ns| format!("{ns}/camera_info"))
            .find(|t| infos.contains(&t.as_str()))
            .or_else(|| (infos.len() == 1).then(|| infos[0].to_string())),
    };
    Ok(Plan {
        colour,
        depth,
        camera_info,
    })
}

/// `didsee bag --list`: the topics, and what would be paired (or why nothing can be).
pub fn listing(scan: &Scan, plan: &Result<Plan, LabError>) -> String {
    let mut s = String::new();
    for f in &scan.files {
        s += &format!("{}\n", f.display());
    }
    s += &format!("{} messages", scan.messages);
    if let Some(d) = &scan.damage {
        s += &format!(" (then: {d})");
    }
    s += "\n";
    let width = scan.topics.iter().map(|t| t.topic.len()).max().unwrap_or(5);
    s += &format!(
        "  {:width$}  {:28} {:>8}  {:8} {}\n",
        "topic", "type", "messages", "encoding", "size"
    );
    for t in &scan.topics {
        let size = t.size.map_or(String::new(), |(w, h)| format!("{w}x{h}"));
        s += &format!(
            "  {:width$}  {:28} {:>8}  {:8} {}\n",
            t.topic,
            t.schema,
            t.messages,
            t.encoding.as_deref().unwrap_or(""),
            size
        );
    }
    match plan {
        Ok(p) => {
            s += &format!("pairs colour {} with depth {}", p.colour, p.depth);
            match &p.camera_info {
                Some(i) => s += &format!("; intrinsics from {i}\n"),
                None => s += "; no CameraInfo topic, so no point cloud\n",
            }
        }
        Err(e) => s += &format!("pairs nothing: {e}\n"),
    }
    s
}

/// `Image` decoding for the main pass: the message, or why it cannot be read.
pub(crate) fn decode_image<'a>(data: &'a [u8], topic: &str) -> Result<Image<'a>, String> {
    msgs::decode::<Image>(data).map_err(|e| format!("{topic}: not a readable {}: {e}", msgs::IMAGE))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(name: &str, schema: &str, encoding: Option<&str>) -> TopicSummary {
        TopicSummary {
            topic: name.into(),
            schema: schema.into(),
            schema_data: Vec::new(),
            messages: 3,
            encoding: encoding.map(str::to_string),
            size: Some((64, 48)),
        }
    }

    fn scan(topics: Vec<TopicSummary>) -> Scan {
        Scan {
            files: vec![],
            topics,
            messages: 9,
            damage: None,
        }
    }

    #[test]
    fn realsense_topics_pair_the_aligned_depth_and_its_camera_info() {
        let s = scan(vec![
            topic("/camera/color/image_raw", msgs::IMAGE, Some("rgb8")),
            topic("/camera/depth/image_rect_raw", msgs::IMAGE, Some("16UC1")),
            topic(
                "/camera/aligned_depth_to_color/image_raw",
                msgs::IMAGE,
                Some("16UC1"),
            ),
            topic("/camera/infra1/image_rect_raw", msgs::IMAGE, Some("mono8")),
            topic("/camera/color/camera_info", msgs::CAMERA_INFO, None),
            topic(
                "/camera/aligned_depth_to_color/camera_info",
                msgs::CAMERA_INFO,
                None,
            ),
        ]);
        let p = plan(&s, &TopicChoice::default()).unwrap();
        assert_eq!(p.depth, "/camera/aligned_depth_to_color/image_raw");
        assert_eq!(p.colour, "/camera/color/image_raw");
        assert_eq!(
            p.camera_info.as_deref(),
            Some("/camera/aligned_depth_to_color/camera_info")
        );
    }

    #[test]
    fn compressed_colour_is_named_as_the_reason() {
        let s = scan(vec![
            topic(
                "/camera/color/image_raw/compressed",
                "sensor_msgs/msg/CompressedImage",
                None,
            ),
            topic("/camera/depth/image_raw", msgs::IMAGE, Some("32FC1")),
        ]);
        let e = plan(&s, &TopicChoice::default()).unwrap_err().to_string();
        assert!(
            e.contains("no colour topic") && e.contains("CompressedImage"),
            "{e}"
        );
        let two = scan(vec![
            topic("/a/image", msgs::IMAGE, Some("rgb8")),
            topic("/b/image", msgs::IMAGE, Some("bgr8")),
            topic("/a/depth", msgs::IMAGE, Some("16UC1")),
        ]);
        let e = plan(&two, &TopicChoice::default()).unwrap_err().to_string();
        assert!(
            e.contains("2 colour topics") && e.contains("--color-topic"),
            "{e}"
        );
    }
}
