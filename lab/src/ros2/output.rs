//! The output recording, written on a thread of its own so that encoding and writing overlap
//! the completion of the next frame: input messages copied as they come, and per completed
//! frame its depth image, class image and point cloud.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::sync::mpsc::Receiver;
use std::sync::Arc;

use didsee_proto::Intrinsics;
use mcap::records::MessageHeader;
use mcap::{McapResult, Writer};

use super::bag::OutputTopics;
use super::image;
use super::msgs::{self, Header};

pub(crate) type McapWriter = Writer<BufWriter<File>>;

/// What the reading side hands the writer, in output order.
pub(crate) enum Out {
    /// An input message of file `file`, copied unchanged (its bytes shared with the
    /// pairing side, not copied).
    Copy {
        file: usize,
        channel: Arc<mcap::Channel<'static>>,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: Arc<Vec<u8>>,
    },
    /// One completed frame.
    Frame(Box<CompletedFrame>),
}

pub(crate) struct CompletedFrame {
    /// The depth message's header: stamp and optical frame.
    pub header: Header,
    /// Log time of the added messages.
    pub time: u64,
    pub width: u32,
    pub height: u32,
    pub depth_m: Vec<f32>,
    pub class_map: Option<Vec<u8>>,
    /// For the point cloud: intrinsics and the colour bytes (`true`: bgr8).
    pub cloud: Option<(Intrinsics, Vec<u8>, bool)>,
}

/// The channels the writer has added.
struct Channels {
    completed: u16,
    points: Option<u16>,
    classes: Option<u16>,
    sequence: u32,
    /// (input file, input channel id) -> output channel id. Output ids are the writer's own:
    /// a split recording's files may reuse ids, and the added topics take ids too.
    copied: HashMap<(usize, u16), u16>,
}

impl Channels {
    fn add(w: &mut McapWriter, t: &OutputTopics, image_schema: &[u8]) -> McapResult<Self> {
        let none = BTreeMap::new();
        let image = w.add_schema(msgs::IMAGE, "ros2msg", image_schema)?;
        let completed = w.add_channel(image, &t.completed, "cdr", &none)?;
        let points = match &t.points {
            Some(topic) => {
                let cloud = msgs::point_cloud2_schema();
                let s = w.add_schema(msgs::POINT_CLOUD2, "ros2msg", cloud.as_bytes())?;
                Some(w.add_channel(s, topic, "cdr", &none)?)
            }
            None => None,
        };
        let classes = match &t.classes {
            Some(topic) => Some(w.add_channel(image, topic, "cdr", &none)?),
            None => None,
        };
        Ok(Self {
            completed,
            points,
            classes,
            sequence: 0,
            copied: HashMap::new(),
        })
    }

    fn copied_channel(
        &mut self,
        w: &mut McapWriter,
        file: usize,
        channel: &mcap::Channel<'_>,
    ) -> McapResult<u16> {
        if let Some(&id) = self.copied.get(&(file, channel.id)) {
            return Ok(id);
        }
        let schema = match &channel.schema {
            Some(s) => w.add_schema(&s.name, &s.encoding, &s.data)?,
            None => 0,
        };
        let id = w.add_channel(
            schema,
            &channel.topic,
            &channel.message_encoding,
            &channel.metadata,
        )?;
        self.copied.insert((file, channel.id), id);
        Ok(id)
    }

    fn put(&mut self, w: &mut McapWriter, channel: u16, time: u64, data: &[u8]) -> McapResult<()> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: time,
            publish_time: time,
        };
        w.write_to_known_channel(&header, data)
    }

    fn frame(&mut self, w: &mut McapWriter, f: &CompletedFrame) -> McapResult<()> {
        let (wd, ht) = (f.width, f.height);
        let depth = image::depth_image(&f.header, wd, ht, &f.depth_m).map_err(cdr)?;
        self.put(w, self.completed, f.time, &depth)?;
        if let (Some(id), Some(classes)) = (self.classes, &f.class_map) {
            let img = image::class_image(&f.header, wd, ht, classes);
            self.put(
                w,
                id,
                f.time,
                &msgs::encode(&img, img.data.len()).map_err(cdr)?,
            )?;
        }
        if let (Some(id), Some((k, colour, bgr))) = (self.points, &f.cloud) {
            let rgb = Some((colour.as_slice(), *bgr));
            let cloud = image::point_cloud(&f.header, wd, ht, &f.depth_m, *k, rgb).map_err(cdr)?;
            self.put(w, id, f.time, &cloud)?;
        }
        Ok(())
    }
}

fn cdr(e: msgs::CdrError) -> mcap::McapError {
    std::io::Error::other(e.to_string()).into()
}

/// Writes everything `rx` brings until the sender hangs up, then finishes the file.
pub(crate) fn write_all(
    rx: Receiver<Out>,
    mut w: McapWriter,
    topics: &OutputTopics,
    image_schema: &[u8],
) -> McapResult<McapWriter> {
    let mut ch = Channels::add(&mut w, topics, image_schema)?;
    for out in rx {
        match out {
            Out::Copy {
                file,
                channel,
                sequence,
                log_time,
                publish_time,
                data,
            } => {
                let id = ch.copied_channel(&mut w, file, &channel)?;
                let header = MessageHeader {
                    channel_id: id,
                    sequence,
                    log_time,
                    publish_time,
                };
                w.write_to_known_channel(&header, &data)?;
            }
            Out::Frame(f) => ch.frame(&mut w, &f)?,
        }
    }
    w.finish()?;
    Ok(w)
}
