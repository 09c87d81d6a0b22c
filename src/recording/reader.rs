//! Reads MCAP recordings back into episodes: our own files (episode metadata
//! in metadata records, one message per stream per step) and ROS 2 bags
//! recorded elsewhere with the same standard types under other topic names.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use std::borrow::Cow;

use mcap::read::ChannelAccumulator;
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::mcap_guard;

use super::episode::*;
use super::msgs::*;
use super::writer::{RUN_SCHEMA, RUN_TOPIC, STORED_RUN_VERSION, StoredRun};
use super::{META_EPISODE, META_RECORDING, ReadConfig, RecordingError, TopicMap};

/// One topic of a recording: its schema and how many messages it holds.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicSummary {
    pub topic: String,
    pub schema: String,
    pub messages: usize,
}

/// What a file holds: its episodes and topics.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    pub episodes: Vec<Episode>,
    /// The model's run stored with each episode (annotated recordings).
    pub runs: Vec<Option<StoredRun>>,
    pub topics: Vec<TopicSummary>,
    /// True when the file carries kubm episode metadata (written by kubm).
    pub native: bool,
    /// The `kubm.recording` metadata record (writer, format version, generator config).
    pub info: BTreeMap<String, String>,
}

/// Largest decompressed chunk we accept (256 MiB); writers use a few MiB.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Refuses a chunk record (`data`, its body) whose declared uncompressed size
/// (bytes 16..24) is over [`MAX_CHUNK_BYTES`], before anything is decompressed.
pub(super) fn check_chunk_size(data: &[u8], path: &Path) -> Result<(), RecordingError> {
    let corrupt = |reason: String| RecordingError::Corrupt {
        path: path.to_path_buf(),
        reason,
    };
    let declared = data
        .get(16..24)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| corrupt(format!("a chunk record of {} bytes", data.len())))?;
    if declared > MAX_CHUNK_BYTES {
        return Err(corrupt(format!(
            "a chunk ({} bytes) declares {declared} bytes uncompressed; at most {MAX_CHUNK_BYTES} are read",
            data.len()
        )));
    }
    Ok(())
}

/// Drives the sans-io MCAP reader over `bytes`, handing each raw record to `f`
/// after its length fields are checked (see `mcap_guard`).
pub(super) fn for_each_record(
    bytes: &[u8],
    path: &Path,
    options: LinearReaderOptions,
    mut f: impl FnMut(u8, &[u8]) -> Result<(), RecordingError>,
) -> Result<(), RecordingError> {
    let mut reader = LinearReader::new_with_options(options);
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        match event.map_err(|source| RecordingError::Mcap {
            path: path.to_path_buf(),
            cause: source,
        })? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { opcode, data } => {
                mcap_guard::check_record(opcode, data).map_err(|reason| {
                    RecordingError::Corrupt {
                        path: path.to_path_buf(),
                        reason,
                    }
                })?;
                f(opcode, data)?;
            }
        }
    }
    Ok(())
}

/// Every message in file order, linked to its channel and schema, with chunk
/// CRCs checked and every record length bounded.
fn for_each_message(
    bytes: &[u8],
    path: &Path,
    mut f: impl FnMut(mcap::Message<'static>) -> Result<(), RecordingError>,
) -> Result<(), RecordingError> {
    let options = LinearReaderOptions::default()
        .with_record_length_limit(MAX_CHUNK_BYTES as usize)
        .with_validate_chunk_crcs(true);
    let mcap_err = |source| RecordingError::Mcap {
        path: path.to_path_buf(),
        cause: source,
    };
    let mut channels = ChannelAccumulator::default();
    let mut past_data_end = false;
    for_each_record(bytes, path, options, |opcode, data| {
        if past_data_end {
            return Ok(());
        }
        match opcode {
            op::DATA_END => past_data_end = true,
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                match mcap::parse_record(opcode, data).map_err(mcap_err)? {
                    Record::Schema { header, data } => {
                        channels
                            .add_schema(header, Cow::Owned(data.into_owned()))
                            .map_err(mcap_err)?;
                    }
                    Record::Channel(c) => channels.add_channel(c).map_err(mcap_err)?,
                    Record::Message { header, data } => {
                        let channel = channels
                            .get(header.channel_id)
                            .ok_or(mcap::McapError::UnknownChannel(
                                header.sequence,
                                header.channel_id,
                            ))
                            .map_err(mcap_err)?;
                        f(mcap::Message {
                            channel,
                            sequence: header.sequence,
                            log_time: header.log_time,
                            publish_time: header.publish_time,
                            data: Cow::Owned(data.into_owned()),
                        })?;
                    }
                    _ => {}
                }
            }
            _ => {}
        }
        Ok(())
    })
}

/// Reads a recording from disk.
pub fn read_recording(path: &Path, cfg: &ReadConfig) -> Result<Recording, RecordingError> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        cause: source,
    })?;
    read_recording_bytes(&bytes, path, cfg)
}

/// Messages of one role, sorted by stamp.
struct Stream<T> {
    topic: String,
    items: Vec<(u64, T)>,
}

impl<T> Stream<T> {
    fn new(topic: &str) -> Self {
        Self {
            topic: topic.to_string(),
            items: Vec::new(),
        }
    }
    fn enabled(&self) -> bool {
        !self.topic.is_empty()
    }
    fn range(&self, lo: u64, hi: u64) -> &[(u64, T)] {
        if lo > hi {
            return &[];
        }
        let a = self.items.partition_point(|(t, _)| *t < lo);
        let b = self.items.partition_point(|(t, _)| *t <= hi);
        &self.items[a..b]
    }
    fn sort(&mut self) {
        self.items.sort_by_key(|(t, _)| *t);
    }
}

/// The stamps of a stream's messages.
fn stamps_of<T>(items: &[(u64, T)]) -> Vec<u64> {
    items.iter().map(|(t, _)| *t).collect()
}

fn nearest<T>(items: &[(u64, T)], t: u64) -> Option<&T> {
    let i = items.partition_point(|(s, _)| *s < t);
    let after = items.get(i);
    let before = i.checked_sub(1).and_then(|j| items.get(j));
    match (before, after) {
        (Some(b), Some(a)) => Some(if t - b.0 <= a.0 - t { &b.1 } else { &a.1 }),
        (Some(b), None) => Some(&b.1),
        (None, Some(a)) => Some(&a.1),
        (None, None) => None,
    }
}

fn short_schema(name: &str) -> String {
    name.replace("/msg/", "/")
}

fn check_schema(
    path: &Path,
    ch: &mcap::Channel<'_>,
    expected: &str,
    expected_text: &str,
) -> Result<(), RecordingError> {
    let found = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
    let enc = ch
        .schema
        .as_ref()
        .map(|s| s.encoding.as_str())
        .unwrap_or("");
    if short_schema(found) != short_schema(expected)
        || enc != "ros2msg"
        || ch.message_encoding != "cdr"
    {
        return Err(RecordingError::Schema {
            path: path.to_path_buf(),
            topic: ch.topic.clone(),
            found: format!("{found} ({enc}, messages {})", ch.message_encoding),
            expected: format!("{expected} (ros2msg, messages cdr)"),
        });
    }
    let text = ch
        .schema
        .as_ref()
        .map(|s| String::from_utf8_lossy(&s.data).into_owned())
        .unwrap_or_default();
    super::schema::check_layout(&text, expected_text).map_err(|why| RecordingError::Schema {
        path: path.to_path_buf(),
        topic: ch.topic.clone(),
        found: format!("{found} whose definition differs: {why}"),
        expected: format!("the standard {expected} definition"),
    })
}

fn stamp_or(header_ns: u64, log_time: u64) -> u64 {
    if header_ns == 0 { log_time } else { header_ns }
}

/// Reads a recording already in memory; `path` names it in errors.
pub fn read_recording_bytes(
    bytes: &[u8],
    path: &Path,
    cfg: &ReadConfig,
) -> Result<Recording, RecordingError> {
    let mcap_err = |source| RecordingError::Mcap {
        path: path.to_path_buf(),
        cause: source,
    };
    let topics = &cfg.topics;

    // Pass 1: metadata records (outside chunks; chunks are skipped whole).
    let mut episode_records = Vec::new();
    let mut info = BTreeMap::new();
    let pass1 = LinearReaderOptions::default()
        .with_record_length_limit(bytes.len())
        .with_emit_chunks(true);
    for_each_record(bytes, path, pass1, |opcode, data| {
        match opcode {
            op::METADATA => {
                if let Record::Metadata(m) = mcap::parse_record(opcode, data).map_err(mcap_err)? {
                    if m.name == META_EPISODE {
                        episode_records.push(m.metadata);
                    } else if m.name == META_RECORDING {
                        info = m.metadata;
                    }
                }
            }
            op::CHUNK => check_chunk_size(data, path)?,
            _ => {}
        }
        Ok(())
    })?;

    // Pass 2: messages, checked against their schemas and decoded.
    let mut c = Collector::new(path, topics).with_markers(&cfg.segment.marker_topic);
    for_each_message(bytes, path, |msg| c.take(&msg))?;
    c.sort();
    c.require_joints()?;
    let streams = c.streams();
    let native = !episode_records.is_empty();
    let mut episodes = Vec::new();
    let mut runs = Vec::new();
    if native {
        for (i, rec) in episode_records.iter().enumerate() {
            let ep = streams.native_episode(i, rec)?;
            runs.push(streams.stored_run(i, &ep)?);
            episodes.push(ep);
        }
    } else {
        episodes = streams.foreign_episodes(cfg)?;
    }
    runs.resize(episodes.len(), None);
    Ok(Recording {
        path: path.to_path_buf(),
        episodes,
        runs,
        topics: c.summary.into_values().collect(),
        native,
        info,
    })
}

/// Every message of the streams we read, decoded and checked against its
/// schema, with a per-topic count.
pub(super) struct Collector<'p> {
    path: &'p Path,
    q: Stream<JointState>,
    a: Stream<JointState>,
    img: Stream<CompressedImage>,
    info: Stream<CameraInfo>,
    trk: Stream<TrackedPoints>,
    feat: Stream<FeatureVector>,
    run: Stream<StoredRun>,
    /// Stamps of the `[segment] marker_topic` messages (any type).
    markers: Stream<()>,
    /// A bag's goal topic (`[topics] goal`).
    goal: Stream<Float64MultiArray>,
    summary: BTreeMap<String, TopicSummary>,
    checked: BTreeMap<u16, ()>,
}

impl<'p> Collector<'p> {
    pub(super) fn new(path: &'p Path, topics: &TopicMap) -> Self {
        Self {
            path,
            q: Stream::new(&topics.joint_states),
            a: Stream::new(&topics.joint_commands),
            img: Stream::new(&topics.image),
            info: Stream::new(&topics.camera_info),
            trk: Stream::new(&topics.tracks),
            feat: Stream::new(&topics.features),
            run: Stream::new(RUN_TOPIC),
            markers: Stream::new(""),
            goal: Stream::new(&topics.goal),
            summary: BTreeMap::new(),
            checked: BTreeMap::new(),
        }
    }

    /// Also collects the stamps of every message on `topic` (episode markers).
    pub(super) fn with_markers(mut self, topic: &str) -> Self {
        self.markers = Stream::new(topic);
        self
    }

    pub(super) fn take(&mut self, msg: &mcap::Message<'_>) -> Result<(), RecordingError> {
        let path = self.path;
        let ch = &msg.channel;
        if self.markers.enabled() && ch.topic == self.markers.topic {
            self.markers.items.push((msg.log_time, ()));
        }
        let entry = self
            .summary
            .entry(ch.topic.clone())
            .or_insert_with(|| TopicSummary {
                topic: ch.topic.clone(),
                schema: ch
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                messages: 0,
            });
        entry.messages += 1;
        let topic = ch.topic.as_str();
        let bad = |reason: String| RecordingError::Message {
            path: path.to_path_buf(),
            topic: topic.to_string(),
            sequence: msg.sequence,
            log_time_ns: msg.log_time,
            reason,
        };
        let checked = &mut self.checked;
        macro_rules! take {
            ($stream:expr, $ty:ty) => {{
                if checked.insert(ch.id, ()).is_none() {
                    check_schema(path, ch, <$ty>::NAME, &<$ty>::schema_text())?;
                }
                let m = <$ty>::decode(&msg.data).map_err(|e| bad(e.to_string()))?;
                $stream
                    .items
                    .push((stamp_or(m.header.stamp_ns, msg.log_time), m));
            }};
        }
        if topic == self.q.topic && self.q.enabled() {
            take!(self.q, JointState)
        } else if topic == self.a.topic && self.a.enabled() {
            take!(self.a, JointState)
        } else if topic == self.img.topic && self.img.enabled() {
            take!(self.img, CompressedImage)
        } else if topic == self.info.topic && self.info.enabled() {
            take!(self.info, CameraInfo)
        } else if topic == self.trk.topic && self.trk.enabled() {
            take!(self.trk, TrackedPoints)
        } else if topic == self.feat.topic && self.feat.enabled() {
            take!(self.feat, FeatureVector)
        } else if topic == self.goal.topic && self.goal.enabled() {
            if checked.insert(ch.id, ()).is_none() {
                check_schema(
                    path,
                    ch,
                    Float64MultiArray::NAME,
                    &Float64MultiArray::schema_text(),
                )?;
            }
            let m = Float64MultiArray::decode(&msg.data).map_err(|e| bad(e.to_string()))?;
            self.goal.items.push((msg.log_time, m));
        } else if topic == RUN_TOPIC {
            if ch.message_encoding != "json" {
                return Err(RecordingError::Schema {
                    path: path.to_path_buf(),
                    topic: topic.to_string(),
                    found: format!("messages {}", ch.message_encoding),
                    expected: format!("{RUN_SCHEMA} (messages json)"),
                });
            }
            let run: StoredRun = serde_json::from_slice(&msg.data)
                .map_err(|e| bad(format!("not a stored run: {e}")))?;
            if run.version != STORED_RUN_VERSION {
                return Err(bad(format!(
                    "stored run version {}, this kubm reads version {STORED_RUN_VERSION}",
                    run.version
                )));
            }
            self.run.items.push((msg.log_time, run));
        }
        Ok(())
    }

    pub(super) fn sort(&mut self) {
        self.q.sort();
        self.a.sort();
        self.img.sort();
        self.info.sort();
        self.trk.sort();
        self.feat.sort();
        self.run.sort();
        self.markers.sort();
        self.goal.sort();
    }

    pub(super) fn require_joints(&self) -> Result<(), RecordingError> {
        for (s, role) in [
            (&self.q, "measured joint states"),
            (&self.a, "commanded joint targets"),
        ] {
            if s.items.is_empty() {
                return Err(RecordingError::MissingTopic {
                    path: self.path.to_path_buf(),
                    topic: s.topic.clone(),
                    role,
                });
            }
        }
        Ok(())
    }

    pub(super) fn streams(&self) -> Streams<'_> {
        Streams {
            path: self.path,
            q: &self.q,
            a: &self.a,
            img: &self.img,
            info: &self.info,
            trk: &self.trk,
            feat: &self.feat,
            run: &self.run,
            markers: &self.markers,
            goal: &self.goal,
        }
    }
}

pub(super) struct Streams<'a> {
    path: &'a Path,
    q: &'a Stream<JointState>,
    a: &'a Stream<JointState>,
    img: &'a Stream<CompressedImage>,
    info: &'a Stream<CameraInfo>,
    trk: &'a Stream<TrackedPoints>,
    feat: &'a Stream<FeatureVector>,
    run: &'a Stream<StoredRun>,
    markers: &'a Stream<()>,
    goal: &'a Stream<Float64MultiArray>,
}

impl Streams<'_> {
    /// The run stored with the episode between `start_ns` and `end_ns`
    /// (annotated recordings), checked against its length.
    pub(super) fn stored_run(
        &self,
        index: usize,
        ep: &Episode,
    ) -> Result<Option<StoredRun>, RecordingError> {
        let (Some(&start_ns), Some(&end_ns)) = (ep.stamps_ns.first(), ep.stamps_ns.last()) else {
            return Ok(None);
        };
        let steps = ep.len();
        let Some((_, run)) = self.run.range(start_ns, end_ns).first() else {
            return Ok(None);
        };
        let bad = |what: &str, n: usize| RecordingError::Mismatch {
            path: self.path.to_path_buf(),
            episode: index,
            topic: format!("{RUN_TOPIC} ({what})"),
            found: n,
            expected: format!("{steps} (one per step)"),
        };
        if run.monitor.steps.len() != steps {
            return Err(bad("monitor steps", run.monitor.steps.len()));
        }
        if !run.predicted_px.is_empty() && run.predicted_px.len() != steps {
            return Err(bad("predicted points", run.predicted_px.len()));
        }
        if !run.replanned_px.is_empty() && run.replanned_px.len() != steps {
            return Err(bad("replanned points", run.replanned_px.len()));
        }
        if run.monitor.plans.is_empty() {
            return Err(bad("plans", 0));
        }
        Ok(Some(run.clone()))
    }
}

fn meta_field<'m>(
    path: &Path,
    rec: &'m BTreeMap<String, String>,
    key: &str,
) -> Result<&'m str, RecordingError> {
    rec.get(key)
        .map(String::as_str)
        .ok_or_else(|| RecordingError::Metadata {
            path: path.to_path_buf(),
            record: META_EPISODE.into(),
            reason: format!("missing key `{key}`"),
        })
}

fn meta_u64(path: &Path, rec: &BTreeMap<String, String>, key: &str) -> Result<u64, RecordingError> {
    let v = meta_field(path, rec, key)?;
    v.parse().map_err(|_| RecordingError::Metadata {
        path: path.to_path_buf(),
        record: META_EPISODE.into(),
        reason: format!("key `{key}`: expected an unsigned integer, found `{v}`"),
    })
}

impl Streams<'_> {
    fn mismatch(
        &self,
        episode: usize,
        topic: &str,
        found: usize,
        expected: String,
    ) -> RecordingError {
        RecordingError::Mismatch {
            path: self.path.to_path_buf(),
            episode,
            topic: topic.to_string(),
            found,
            expected,
        }
    }

    fn msg_err(&self, topic: &str, stamp_ns: u64, reason: String) -> RecordingError {
        RecordingError::Message {
            path: self.path.to_path_buf(),
            topic: topic.into(),
            sequence: 0,
            log_time_ns: stamp_ns,
            reason,
        }
    }

    /// Puts a joint message's positions in the order of `names`.
    fn joint_row(
        &self,
        topic: &str,
        stamp: u64,
        m: &JointState,
        names: &[String],
        out: &mut Series,
    ) -> Result<(), RecordingError> {
        if m.name.len() != m.position.len() && !m.name.is_empty() {
            return Err(self.msg_err(
                topic,
                stamp,
                format!(
                    "{} joint names but {} positions",
                    m.name.len(),
                    m.position.len()
                ),
            ));
        }
        if m.name == names || (m.name.is_empty() && m.position.len() == names.len()) {
            out.push(&m.position);
            return Ok(());
        }
        let mut row = Vec::with_capacity(names.len());
        for n in names {
            match m.name.iter().position(|x| x == n) {
                Some(i) => row.push(m.position[i]),
                None => {
                    return Err(self.msg_err(
                        topic,
                        stamp,
                        format!("joint `{n}` missing (message has {:?})", m.name),
                    ));
                }
            }
        }
        out.push(&row);
        Ok(())
    }

    fn frame(&self, stamp: u64, m: &CompressedImage) -> Result<Frame, RecordingError> {
        let format = ImageFormat::from_ros(&m.format)
            .or_else(|| ImageFormat::sniff(&m.data))
            .ok_or_else(|| {
                self.msg_err(
                    &self.img.topic,
                    stamp,
                    format!("image format `{}`: expected png or jpeg", m.format),
                )
            })?;
        // The bytes must be what the message says they are: a frame that
        // is not a PNG or JPEG would only fail later, far from its file.
        if ImageFormat::sniff(&m.data) != Some(format) {
            let head: Vec<String> = m.data.iter().take(8).map(|b| format!("{b:02x}")).collect();
            return Err(self.msg_err(
                &self.img.topic,
                stamp,
                format!(
                    "image data of {} bytes starting {} is not {}: expected {} bytes",
                    m.data.len(),
                    if head.is_empty() {
                        "(empty)".into()
                    } else {
                        head.join(" ")
                    },
                    format.as_str(),
                    format.as_str()
                ),
            ));
        }
        Ok(Frame {
            format,
            data: m.data.clone(),
        })
    }

    fn tracks(
        &self,
        episode: usize,
        msgs: &[(u64, TrackedPoints)],
    ) -> Result<Option<Tracks>, RecordingError> {
        let Some((_, first)) = msgs.first() else {
            return Ok(None);
        };
        let n = first.x_px.len();
        let mut tr = Tracks {
            n_points: n,
            points_px: Vec::with_capacity(n * msgs.len()),
            visible: Vec::new(),
        };
        for (t, (stamp, m)) in msgs.iter().enumerate() {
            if m.x_px.len() != n || m.y_px.len() != n || m.visible.len() != n {
                return Err(self.msg_err(
                    &self.trk.topic,
                    *stamp,
                    format!(
                        "episode {episode} step {t}: x_px, y_px and visible must all have {n} entries, found {}, {}, {}",
                        m.x_px.len(),
                        m.y_px.len(),
                        m.visible.len()
                    ),
                ));
            }
            tr.points_px
                .extend(m.x_px.iter().zip(&m.y_px).map(|(&x, &y)| [x, y]));
            tr.visible.extend_from_slice(&m.visible);
        }
        Ok(Some(tr))
    }

    fn features(
        &self,
        episode: usize,
        msgs: &[(u64, FeatureVector)],
    ) -> Result<Option<Series>, RecordingError> {
        let Some((_, first)) = msgs.first() else {
            return Ok(None);
        };
        let mut s = Series::new(first.data.len());
        for (t, (stamp, m)) in msgs.iter().enumerate() {
            if m.data.len() != s.dim {
                return Err(self.msg_err(
                    &self.feat.topic,
                    *stamp,
                    format!(
                        "episode {episode} step {t}: expected {} values, found {}",
                        s.dim,
                        m.data.len()
                    ),
                ));
            }
            s.push(&m.data);
        }
        Ok(Some(s))
    }

    /// An episode we wrote: every stream has exactly one message per step.
    pub(super) fn native_episode(
        &self,
        index: usize,
        rec: &BTreeMap<String, String>,
    ) -> Result<Episode, RecordingError> {
        let path = self.path;
        let meta_json = meta_field(path, rec, "meta_json")?;
        let meta: EpisodeMeta =
            serde_json::from_str(meta_json).map_err(|e| RecordingError::Metadata {
                path: path.to_path_buf(),
                record: META_EPISODE.into(),
                reason: format!("episode {index}: key `meta_json`: {e}"),
            })?;
        let start = meta_u64(path, rec, "start_ns")?;
        let end = meta_u64(path, rec, "end_ns")?;
        let steps = meta_u64(path, rec, "steps")? as usize;
        if start > end {
            return Err(RecordingError::Metadata {
                path: path.to_path_buf(),
                record: META_EPISODE.into(),
                reason: format!("episode {index}: start_ns {start} is after end_ns {end}"),
            });
        }
        let names: Vec<String> = meta.joints.iter().map(|j| j.name.clone()).collect();

        let qs = self.q.range(start, end);
        if qs.len() != steps {
            return Err(self.mismatch(
                index,
                &self.q.topic,
                qs.len(),
                format!("{steps} (one per step)"),
            ));
        }
        let stamps = stamps_of(qs);
        let aligned = |topic: &str, got: &[u64], optional: bool| -> Result<bool, RecordingError> {
            if optional && got.is_empty() {
                return Ok(false);
            }
            if got.len() != steps {
                return Err(self.mismatch(
                    index,
                    topic,
                    got.len(),
                    format!("{steps} (one per step)"),
                ));
            }
            if let Some(i) = got.iter().zip(&stamps).position(|(a, b)| a != b) {
                return Err(self.msg_err(
                    topic,
                    got[i],
                    format!(
                        "episode {index} step {i}: stamp differs from the joint state's {}",
                        stamps[i]
                    ),
                ));
            }
            Ok(true)
        };
        let as_ = self.a.range(start, end);
        aligned(&self.a.topic, &stamps_of(as_), false)?;
        let mut q = Series::new(names.len());
        let mut a = Series::new(names.len());
        for ((t, m), (ta, ma)) in qs.iter().zip(as_) {
            self.joint_row(&self.q.topic, *t, m, &names, &mut q)?;
            self.joint_row(&self.a.topic, *ta, ma, &names, &mut a)?;
        }
        let imgs = self.img.range(start, end);
        let mut frames = Vec::new();
        if aligned(&self.img.topic, &stamps_of(imgs), true)? {
            for (t, m) in imgs {
                frames.push(self.frame(*t, m)?);
            }
        }
        let trk = self.trk.range(start, end);
        aligned(&self.trk.topic, &stamps_of(trk), true)?;
        let feat = self.feat.range(start, end);
        aligned(&self.feat.topic, &stamps_of(feat), true)?;
        let ep = Episode {
            meta,
            stamps_ns: stamps,
            q,
            a,
            frames,
            tracks: self.tracks(index, trk)?,
            features: self.features(index, feat)?,
        };
        ep.validate().map_err(|source| RecordingError::Invalid {
            path: path.to_path_buf(),
            episode: index,
            cause: source,
        })?;
        Ok(ep)
    }

    /// The episodes of a bag recorded elsewhere: one, or as many as the
    /// topic map's `[segment]` rule cuts it into.
    fn foreign_episodes(&self, cfg: &ReadConfig) -> Result<Vec<Episode>, RecordingError> {
        let clock: Vec<u64> = if self.img.items.is_empty() {
            stamps_of(&self.q.items)
        } else {
            stamps_of(&self.img.items)
        };
        let ranges = self.segments(cfg, &clock)?;
        ranges
            .iter()
            .enumerate()
            .map(|(k, &(lo, hi))| self.foreign_episode(cfg, k, lo, hi))
            .collect()
    }

    /// The goal topic's value for an episode between `lo` and `hi`: the last
    /// message at or before `lo`, else the first one inside.
    fn goal_at(&self, lo: u64, hi: u64) -> Option<Vec<f64>> {
        let items = &self.goal.items;
        let before = items.partition_point(|(t, _)| *t <= lo);
        let pick = if before > 0 {
            items.get(before - 1)
        } else {
            items.first().filter(|(t, _)| *t <= hi)
        };
        pick.map(|(_, m)| m.data.clone())
    }

    /// Inclusive stamp ranges of the bag's episodes.
    fn segments(&self, cfg: &ReadConfig, clock: &[u64]) -> Result<Vec<(u64, u64)>, RecordingError> {
        let (Some(&first), Some(&last)) = (clock.first(), clock.last()) else {
            return Ok(Vec::new());
        };
        let seg = &cfg.segment;
        let groups = |cut: &dyn Fn(usize) -> bool| -> Vec<(u64, u64)> {
            let mut out = Vec::new();
            let mut start = 0;
            for i in 1..=clock.len() {
                if i == clock.len() || cut(i) {
                    out.push((clock[start], clock[i - 1]));
                    start = i;
                }
            }
            out
        };
        if let Some(gap) = seg.gap_secs {
            let gap_ns = (gap * 1e9) as u64;
            return Ok(groups(&|i| clock[i] - clock[i - 1] > gap_ns));
        }
        if !seg.marker_topic.is_empty() {
            let marks = stamps_of(&self.markers.items);
            if marks.is_empty() {
                return Err(RecordingError::MissingTopic {
                    path: self.path.to_path_buf(),
                    topic: seg.marker_topic.clone(),
                    role: "episode markers ([segment] marker_topic)",
                });
            }
            let group = |t: u64| marks.partition_point(|&m| m <= t);
            return Ok(groups(&|i| group(clock[i]) != group(clock[i - 1])));
        }
        if !seg.ranges_secs.is_empty() {
            let mut out: Vec<(u64, u64)> = Vec::new();
            for (i, [a, b]) in seg.ranges_secs.iter().enumerate() {
                let (lo, hi) = (first + (a * 1e9) as u64, first + (b * 1e9) as u64);
                let steps = clock.iter().filter(|&&t| t >= lo && t <= hi).count();
                let span = (last - first) as f64 * 1e-9;
                if steps == 0 {
                    return Err(RecordingError::Config {
                        path: self.path.to_path_buf(),
                        reason: format!(
                            "[segment] ranges_secs[{i}] = [{a}, {b}]: no steps there (the bag's steps span 0 to {span:.3} s)"
                        ),
                    });
                }
                if out.last().is_some_and(|&(_, prev_hi)| lo <= prev_hi) {
                    return Err(RecordingError::Config {
                        path: self.path.to_path_buf(),
                        reason: format!(
                            "[segment] ranges_secs[{i}] = [{a}, {b}]: expected ranges in order, each after the one before"
                        ),
                    });
                }
                out.push((lo, hi));
            }
            return Ok(out);
        }
        Ok(vec![(first, last)])
    }

    /// Episode `index` of a bag recorded elsewhere, between stamps `lo` and
    /// `hi`: steps follow the camera (or the measured joints when there is no
    /// camera), other streams are sampled at the nearest stamp; tracks and
    /// features must have one message per step.
    fn foreign_episode(
        &self,
        cfg: &ReadConfig,
        index: usize,
        lo: u64,
        hi: u64,
    ) -> Result<Episode, RecordingError> {
        let path = self.path;
        let (qs, as_, imgs) = (
            self.q.range(lo, hi),
            self.a.range(lo, hi),
            self.img.range(lo, hi),
        );
        for (items, topic) in [
            (qs.is_empty(), &self.q.topic),
            (as_.is_empty(), &self.a.topic),
        ] {
            if items {
                return Err(self.mismatch(
                    index,
                    topic,
                    0,
                    "at least one message in the episode's span".into(),
                ));
            }
        }
        let clock: Vec<u64> = if imgs.is_empty() {
            stamps_of(qs)
        } else {
            stamps_of(imgs)
        };
        let names: Vec<String> = if cfg.episode.joints.is_empty() {
            qs[0].1.name.clone()
        } else {
            cfg.episode.joints.clone()
        };
        if names.is_empty() {
            return Err(self.msg_err(
                &self.q.topic,
                qs[0].0,
                "the first joint state names no joints; list them under [episode] joints in the topic map".into(),
            ));
        }
        let mut q = Series::new(names.len());
        let mut a = Series::new(names.len());
        for &t in &clock {
            if let Some(m) = nearest(qs, t) {
                self.joint_row(&self.q.topic, t, m, &names, &mut q)?;
            }
            if let Some(m) = nearest(as_, t) {
                self.joint_row(&self.a.topic, t, m, &names, &mut a)?;
            }
        }
        let mut diffs: Vec<u64> = clock
            .windows(2)
            .map(|w| w[1].saturating_sub(w[0]))
            .collect();
        diffs.sort_unstable();
        let dt_secs = diffs
            .get(diffs.len() / 2)
            .map(|&d| d as f64 * 1e-9)
            .unwrap_or(0.0);
        let camera = match self.info.items.first() {
            Some((_, ci)) => Some(CameraSpec {
                width_px: ci.width,
                height_px: ci.height,
                fx_px: ci.k[0],
                fy_px: ci.k[4],
                cx_px: ci.k[2],
                cy_px: ci.k[5],
            }),
            None if !imgs.is_empty() => {
                return Err(RecordingError::MissingTopic {
                    path: path.to_path_buf(),
                    topic: self.info.topic.clone(),
                    role: "camera intrinsics for the image topic",
                });
            }
            None => None,
        };
        let mut frames = Vec::with_capacity(imgs.len());
        for (t, m) in imgs {
            frames.push(self.frame(*t, m)?);
        }
        let steps = clock.len();
        let trk = self.trk.range(lo, hi);
        if !trk.is_empty() && trk.len() != steps {
            return Err(self.mismatch(
                index,
                &self.trk.topic,
                trk.len(),
                format!("{steps} (one per step)"),
            ));
        }
        let feat = self.feat.range(lo, hi);
        if !feat.is_empty() && feat.len() != steps {
            return Err(self.mismatch(
                index,
                &self.feat.topic,
                feat.len(),
                format!("{steps} (one per step)"),
            ));
        }
        let over = cfg.override_for(index);
        let stem = || {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "unknown".into())
        };
        let task = over
            .and_then(|o| o.task.clone())
            .or_else(|| (!cfg.episode.task.is_empty()).then(|| cfg.episode.task.clone()))
            .unwrap_or_else(stem);
        let robot = if cfg.episode.robot.is_empty() {
            "unknown".to_string()
        } else {
            cfg.episode.robot.clone()
        };
        let ep = Episode {
            meta: EpisodeMeta {
                task,
                robot,
                joints: names
                    .into_iter()
                    .map(|name| {
                        let lim = cfg.episode.limits.get(&name);
                        JointSpec {
                            lower: lim.map(|l| l[0]),
                            upper: lim.map(|l| l[1]),
                            name,
                        }
                    })
                    .collect(),
                dt_secs,
                camera,
                goal: over
                    .and_then(|o| o.goal.clone())
                    .or_else(|| self.goal_at(lo, hi))
                    .or_else(|| cfg.episode.goal.clone()),
                split: over.and_then(|o| o.split).unwrap_or(cfg.episode.split),
                seed: over
                    .and_then(|o| o.seed)
                    .or(cfg.episode.seed)
                    .unwrap_or(index as u64),
                success: over
                    .and_then(|o| o.success)
                    .or(cfg.episode.success)
                    .unwrap_or(false),
                events: Vec::new(),
            },
            stamps_ns: clock,
            q,
            a,
            frames,
            tracks: self.tracks(index, trk)?,
            features: self.features(index, feat)?,
        };
        ep.validate().map_err(|source| RecordingError::Invalid {
            path: path.to_path_buf(),
            episode: index,
            cause: source,
        })?;
        Ok(ep)
    }
}
