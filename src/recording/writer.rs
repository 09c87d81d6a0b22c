//! Writes episodes to MCAP: profile `ros2`, `cdr` messages with `ros2msg`
//! schemas, zstd chunks, indexes and statistics, episode metadata in metadata
//! records. Files are written to a temporary file and renamed into place, so a
//! failed write never leaves a half-written recording behind.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};

use super::episode::{Episode, ImageFormat};
use super::msgs::*;
use super::{FORMAT_VERSION, META_EPISODE, META_RECORDING, RecordingError, TopicMap};

/// Frame id of the camera optical frame in the messages we write.
pub const CAMERA_FRAME: &str = "camera";
/// Frame id of the robot base in joint messages.
pub const BASE_FRAME: &str = "base";

/// Colour of visible tracked points in the annotation overlay (green). The
/// tracks' colours are part of every recording's bytes, so they keep their
/// encoded values (close to [`crate::palette::TRACKED`] and `HIDDEN`) and
/// recordings stay reproducible byte for byte.
pub const TRACK_VISIBLE_COLOR: Color = Color {
    r: 0.1,
    g: 0.9,
    b: 0.2,
    a: 1.0,
};
/// Colour of hidden tracked points (grey, half transparent).
pub const TRACK_HIDDEN_COLOR: Color = Color {
    r: 0.6,
    g: 0.6,
    b: 0.6,
    a: 0.5,
};

struct Channels {
    joint_states: u16,
    joint_commands: u16,
    image: u16,
    camera_info: u16,
    tracks: u16,
    annotations: u16,
    features: u16,
    events: u16,
}

fn add<W: Write + Seek>(
    w: &mut mcap::Writer<W>,
    topic: &str,
    schema_name: &str,
    schema_text: String,
) -> Result<u16, mcap::McapError> {
    let schema = w.add_schema(schema_name, "ros2msg", schema_text.as_bytes())?;
    w.add_channel(schema, topic, "cdr", &BTreeMap::new())
}

/// A model's view of one episode, written next to it so Foxglove draws it over
/// the camera image: predicted points (and residual lines to the tracked
/// points) in the annotations, the monitor's state per step on its own topic.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Overlay {
    /// Predicted points of the first plan per step (pixels).
    pub predicted_px: Vec<Vec<[f32; 2]>>,
    /// After a replan, the points of the plan followed at each step (`None`
    /// while the first plan is followed); residual lines then start here.
    pub replanned_px: Vec<Option<Vec<[f32; 2]>>>,
    /// The monitor per step: error (`None`: nothing to compare), visible
    /// points, whether the trigger rule fired.
    pub monitor: Vec<(Option<f64>, u32, bool)>,
    pub threshold: f64,
    /// Everything the viewer needs to show the run as it happened without
    /// the model (on [`RUN_TOPIC`]).
    pub run: Option<Box<StoredRun>>,
}

/// A model's run over an episode as the monitor saw it: written into
/// annotated recordings (one JSON message on [`RUN_TOPIC`] at the episode's
/// first stamp) so that `kubm view` shows the run as it happened, replans
/// and plans included, without the model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StoredRun {
    /// Version of this layout.
    pub version: u32,
    /// The model ran the episode closed loop (its commands are the model's);
    /// else the monitor was replayed over a recording.
    pub closed_loop: bool,
    /// Threshold the run used (the metric's unit).
    pub threshold: f64,
    /// The perturbation's step, if any.
    pub event_step: Option<usize>,
    /// The first plan's points per step (pixels).
    pub predicted_px: Vec<Vec<[f32; 2]>>,
    /// After a replan, the followed plan's points per step.
    pub replanned_px: Vec<Option<Vec<[f32; 2]>>>,
    /// Every step, replan and plan of the monitor.
    pub monitor: crate::monitor::MonitorTrace,
}

/// Version of [`StoredRun`]'s layout.
pub const STORED_RUN_VERSION: u32 = 1;

/// The JSON Schema of a stored run (its top-level fields), for tools that
/// decode JSON channels (Foxglove).
const RUN_JSON_SCHEMA: &str = r#"{"type":"object","title":"kubm.StoredRun","properties":{"version":{"type":"integer"},"closed_loop":{"type":"boolean"},"threshold":{"type":"number"},"event_step":{"type":["integer","null"]},"predicted_px":{"type":"array"},"replanned_px":{"type":"array"},"monitor":{"type":"object"}}}"#;

/// Topic of the stored runs in annotated recordings.
pub const RUN_TOPIC: &str = "/kubm/run";
/// Schema name of a stored run (JSON).
pub const RUN_SCHEMA: &str = "kubm.StoredRun";

/// Topic of the monitor's state in annotated recordings.
pub const MONITOR_TOPIC: &str = "/kubm/monitor";

/// An overlay colour of the palette as Foxglove's `Color`.
fn palette_color(c: crate::palette::Rgb, alpha: f64) -> Color {
    let [r, g, b, a] = crate::palette::unit(c, alpha);
    Color { r, g, b, a }
}

/// Encodes episodes as an MCAP file in memory.
pub fn encode_recording(
    episodes: &[Episode],
    topics: &TopicMap,
    info: &BTreeMap<String, String>,
) -> Result<Vec<u8>, RecordingError> {
    let mut cursor = std::io::Cursor::new(Vec::new());
    write_to(
        &mut cursor,
        episodes,
        &[],
        topics,
        info,
        &[],
        Path::new("<memory>"),
    )?;
    Ok(cursor.into_inner())
}

/// Chunks are Zstandard-compressed where the build has it (everywhere but
/// the browser build).
#[cfg(feature = "zstd")]
const CHUNK_COMPRESSION: Option<mcap::Compression> = Some(mcap::Compression::Zstd);
#[cfg(not(feature = "zstd"))]
const CHUNK_COMPRESSION: Option<mcap::Compression> = None;

/// Writes episodes to `path` atomically (temporary file in the same folder, then rename).
/// `info` goes into the `kubm.recording` metadata record (e.g. the generator's config).
pub fn write_recording(
    path: &Path,
    episodes: &[Episode],
    topics: &TopicMap,
    info: &BTreeMap<String, String>,
) -> Result<(), RecordingError> {
    write_recording_annotated(path, episodes, &[], topics, info)
}

/// [`write_recording`] with a model overlay for each episode that has one
/// (`overlays[i]` belongs to `episodes[i]`; missing or `None`: no overlay).
pub fn write_recording_annotated(
    path: &Path,
    episodes: &[Episode],
    overlays: &[Option<Overlay>],
    topics: &TopicMap,
    info: &BTreeMap<String, String>,
) -> Result<(), RecordingError> {
    write_recording_with(path, episodes, overlays, topics, info, &[])
}

/// [`write_recording_annotated`] with more metadata records (`name`, its
/// key-value pairs), such as a viewer layout.
pub fn write_recording_with(
    path: &Path,
    episodes: &[Episode],
    overlays: &[Option<Overlay>],
    topics: &TopicMap,
    info: &BTreeMap<String, String>,
    extra: &[(String, BTreeMap<String, String>)],
) -> Result<(), RecordingError> {
    let io_err = |source| RecordingError::Io {
        path: path.to_path_buf(),
        cause: source,
    };
    // The encoder's own errors travel out through the I/O error's payload.
    let mut failed: Option<RecordingError> = None;
    let written = crate::files::write_atomic_with(path, |w| {
        write_to(w, episodes, overlays, topics, info, extra, path).map_err(|e| {
            failed = Some(e);
            std::io::Error::other("encoding failed")
        })
    });
    match (written, failed) {
        (_, Some(e)) => Err(e),
        (Err(e), None) => Err(io_err(e)),
        (Ok(()), None) => Ok(()),
    }
}

fn write_to<W: Write + Seek>(
    out: W,
    episodes: &[Episode],
    overlays: &[Option<Overlay>],
    topics: &TopicMap,
    info: &BTreeMap<String, String>,
    extra: &[(String, BTreeMap<String, String>)],
    path: &Path,
) -> Result<(), RecordingError> {
    check_episodes(episodes, path)?;
    let mcap_err = |source| RecordingError::Mcap {
        path: path.to_path_buf(),
        cause: source,
    };
    let opts = mcap::WriteOptions::new()
        .profile("ros2")
        .library(concat!("kubm ", env!("CARGO_PKG_VERSION")))
        .compression(CHUNK_COMPRESSION)
        .chunk_size(Some(4 << 20));
    #[cfg(feature = "zstd")]
    let opts = opts.compression_level(3);
    let mut w = opts.create(out).map_err(mcap_err)?;
    let ch = add_channels(&mut w, topics).map_err(mcap_err)?;

    // The monitor channel exists only in annotated recordings.
    let monitor_channel = if overlays.iter().any(Option::is_some) {
        Some(
            add(
                &mut w,
                MONITOR_TOPIC,
                MonitorState::NAME,
                MonitorState::schema_text(),
            )
            .map_err(mcap_err)?,
        )
    } else {
        None
    };

    // Stored runs: JSON messages, one per annotated episode.
    let run_channel = if overlays.iter().flatten().any(|o| o.run.is_some()) {
        let schema = w
            .add_schema(RUN_SCHEMA, "jsonschema", RUN_JSON_SCHEMA.as_bytes())
            .map_err(mcap_err)?;
        Some(
            w.add_channel(schema, RUN_TOPIC, "json", &BTreeMap::new())
                .map_err(mcap_err)?,
        )
    } else {
        None
    };

    let mut rec = info.clone();
    rec.insert("format_version".to_string(), FORMAT_VERSION.to_string());
    rec.insert("episodes".to_string(), episodes.len().to_string());
    rec.insert(
        "writer".to_string(),
        concat!("kubm ", env!("CARGO_PKG_VERSION")).to_string(),
    );
    w.write_metadata(&Metadata {
        name: META_RECORDING.into(),
        metadata: rec,
    })
    .map_err(mcap_err)?;
    for (name, metadata) in extra {
        w.write_metadata(&Metadata {
            name: name.clone(),
            metadata: metadata.clone(),
        })
        .map_err(mcap_err)?;
    }

    let mut seq = BTreeMap::<u16, u32>::new();
    let mut put = |w: &mut mcap::Writer<W>, channel_id: u16, stamp_ns: u64, data: &[u8]| {
        let s = seq.entry(channel_id).or_insert(0);
        *s += 1;
        let header = MessageHeader {
            channel_id,
            sequence: *s,
            log_time: stamp_ns,
            publish_time: stamp_ns,
        };
        w.write_to_known_channel(&header, data)
    };

    for (index, ep) in episodes.iter().enumerate() {
        let overlay = overlays.get(index).and_then(Option::as_ref);
        w.write_metadata(&episode_metadata(ep, index, path)?)
            .map_err(mcap_err)?;

        let names: Vec<String> = ep.meta.joints.iter().map(|j| j.name.clone()).collect();
        let camera_info = ep.meta.camera.as_ref().map(|c| CameraInfo {
            header: Header::new(0, CAMERA_FRAME),
            height: c.height_px,
            width: c.width_px,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [c.fx_px, 0.0, c.cx_px, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                c.fx_px, 0.0, c.cx_px, 0.0, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..Default::default()
        });
        if let (Some(run), Some(id)) = (overlay.and_then(|o| o.run.as_deref()), run_channel) {
            let json = serde_json::to_vec(run).map_err(|e| RecordingError::Encode {
                path: path.to_path_buf(),
                what: format!("episode {index}'s stored run"),
                reason: e.to_string(),
            })?;
            put(&mut w, id, ep.stamps_ns[0], &json).map_err(mcap_err)?;
        }
        for t in 0..ep.len() {
            let stamp = ep.stamps_ns[t];
            if let Some(ci) = &camera_info
                && !ep.frames.is_empty()
            {
                let mut ci = ci.clone();
                ci.header.stamp_ns = stamp;
                put(&mut w, ch.camera_info, stamp, &ci.encode()).map_err(mcap_err)?;
            }
            if let Some(f) = ep.frames.get(t) {
                let msg = CompressedImage {
                    header: Header::new(stamp, CAMERA_FRAME),
                    format: f.format.as_str().into(),
                    data: f.data.clone(),
                };
                put(&mut w, ch.image, stamp, &msg.encode()).map_err(mcap_err)?;
            }
            let js = |pos: &[f64]| JointState {
                header: Header::new(stamp, BASE_FRAME),
                name: names.clone(),
                position: pos.to_vec(),
                velocity: vec![],
                effort: vec![],
            };
            put(&mut w, ch.joint_states, stamp, &js(ep.q.row(t)).encode()).map_err(mcap_err)?;
            put(&mut w, ch.joint_commands, stamp, &js(ep.a.row(t)).encode()).map_err(mcap_err)?;
            if let Some(tr) = &ep.tracks {
                let pts = tr.points_at(t);
                let vis = tr.visible_at(t);
                let msg = TrackedPoints {
                    header: Header::new(stamp, CAMERA_FRAME),
                    x_px: pts.iter().map(|p| p[0]).collect(),
                    y_px: pts.iter().map(|p| p[1]).collect(),
                    visible: vis.to_vec(),
                };
                put(&mut w, ch.tracks, stamp, &msg.encode()).map_err(mcap_err)?;
                let ann = annotations(stamp, pts, vis, overlay, t);
                put(&mut w, ch.annotations, stamp, &ann.encode()).map_err(mcap_err)?;
            }
            if let (Some(o), Some(id)) = (overlay, monitor_channel)
                && let Some(&(error, visible, triggered)) = o.monitor.get(t)
            {
                let msg = MonitorState {
                    header: Header::new(stamp, CAMERA_FRAME),
                    error: error.unwrap_or(f64::NAN),
                    has_error: error.is_some(),
                    threshold: o.threshold,
                    visible,
                    triggered,
                };
                put(&mut w, id, stamp, &msg.encode()).map_err(mcap_err)?;
            }
            if let Some(f) = &ep.features {
                let msg = FeatureVector {
                    header: Header::new(stamp, CAMERA_FRAME),
                    data: f.row(t).to_vec(),
                };
                put(&mut w, ch.features, stamp, &msg.encode()).map_err(mcap_err)?;
            }
            for e in ep.meta.events.iter().filter(|e| e.step == t) {
                let msg = EpisodeEventMsg {
                    header: Header::new(stamp, BASE_FRAME),
                    step: t as u32,
                    kind: e.kind.name().into(),
                    detail_json: serde_json::to_string(&e.kind).unwrap_or_default(),
                };
                put(&mut w, ch.events, stamp, &msg.encode()).map_err(mcap_err)?;
            }
        }
    }
    w.finish().map_err(mcap_err)?;
    Ok(())
}

/// Every episode valid, and no two overlapping in time.
fn check_episodes(episodes: &[Episode], path: &Path) -> Result<(), RecordingError> {
    if episodes.is_empty() {
        return Err(RecordingError::Encode {
            path: path.to_path_buf(),
            what: "the recording".into(),
            reason: "no episodes to write".into(),
        });
    }
    for (i, ep) in episodes.iter().enumerate() {
        ep.validate().map_err(|e| RecordingError::Invalid {
            path: path.to_path_buf(),
            episode: i,
            cause: e,
        })?;
        if i > 0 && episodes[i - 1].stamps_ns.last() >= ep.stamps_ns.first() {
            return Err(RecordingError::Invalid {
                path: path.to_path_buf(),
                episode: i,
                cause: super::episode::InvalidEpisode {
                    field: "stamps[0]".into(),
                    expected:
                        "a time after the previous episode's last step (episodes must not overlap)"
                            .into(),
                },
            });
        }
    }
    Ok(())
}

/// The channels of a recording, in the order they are written.
fn add_channels<W: Write + Seek>(
    w: &mut mcap::Writer<W>,
    topics: &TopicMap,
) -> Result<Channels, mcap::McapError> {
    Ok(Channels {
        joint_states: add(
            w,
            &topics.joint_states,
            JointState::NAME,
            JointState::schema_text(),
        )?,
        joint_commands: add(
            w,
            &topics.joint_commands,
            JointState::NAME,
            JointState::schema_text(),
        )?,
        image: add(
            w,
            &topics.image,
            CompressedImage::NAME,
            CompressedImage::schema_text(),
        )?,
        camera_info: add(
            w,
            &topics.camera_info,
            CameraInfo::NAME,
            CameraInfo::schema_text(),
        )?,
        tracks: add(
            w,
            &topics.tracks,
            TrackedPoints::NAME,
            TrackedPoints::schema_text(),
        )?,
        annotations: add(
            w,
            &topics.annotations,
            ImageAnnotations::NAME,
            ImageAnnotations::schema_text(),
        )?,
        features: add(
            w,
            &topics.features,
            FeatureVector::NAME,
            FeatureVector::schema_text(),
        )?,
        events: add(
            w,
            &topics.events,
            EpisodeEventMsg::NAME,
            EpisodeEventMsg::schema_text(),
        )?,
    })
}

/// The image annotations of step `t`: the tracked points, and with an
/// overlay the predicted and replanned points and the residuals.
fn annotations(
    stamp: u64,
    pts: &[[f32; 2]],
    vis: &[bool],
    overlay: Option<&Overlay>,
    t: usize,
) -> ImageAnnotations {
    let mut ann = ImageAnnotations {
        points: vec![PointsAnnotation {
            stamp_ns: stamp,
            kind: PointsAnnotation::POINTS,
            points_px: pts
                .iter()
                .map(|p| [f64::from(p[0]), f64::from(p[1])])
                .collect(),
            outline_color: TRACK_VISIBLE_COLOR,
            outline_colors: vis
                .iter()
                .map(|&v| {
                    if v {
                        TRACK_VISIBLE_COLOR
                    } else {
                        TRACK_HIDDEN_COLOR
                    }
                })
                .collect(),
            fill_color: TRACK_VISIBLE_COLOR,
            thickness: 2.0,
        }],
    };
    if let Some(pred) = overlay.and_then(|o| o.predicted_px.get(t)) {
        ann.points.push(PointsAnnotation {
            stamp_ns: stamp,
            kind: PointsAnnotation::POINTS,
            points_px: pred
                .iter()
                .map(|p| [f64::from(p[0]), f64::from(p[1])])
                .collect(),
            outline_color: palette_color(crate::palette::PREDICTED, 1.0),
            outline_colors: Vec::new(),
            fill_color: palette_color(crate::palette::PREDICTED, 1.0),
            thickness: 2.0,
        });
        let replanned = overlay
            .and_then(|o| o.replanned_px.get(t))
            .and_then(Option::as_ref);
        if let Some(re) = replanned {
            ann.points.push(PointsAnnotation {
                stamp_ns: stamp,
                kind: PointsAnnotation::POINTS,
                points_px: re
                    .iter()
                    .map(|p| [f64::from(p[0]), f64::from(p[1])])
                    .collect(),
                outline_color: palette_color(crate::palette::REPLANNED, 1.0),
                outline_colors: Vec::new(),
                fill_color: palette_color(crate::palette::REPLANNED, 1.0),
                thickness: 2.0,
            });
        }
        // Residuals from the plan the monitor compares with.
        let monitored = replanned.unwrap_or(pred);
        let mut lines = Vec::new();
        for ((p, o), &v) in monitored.iter().zip(pts).zip(vis) {
            if v {
                lines.push([f64::from(p[0]), f64::from(p[1])]);
                lines.push([f64::from(o[0]), f64::from(o[1])]);
            }
        }
        ann.points.push(PointsAnnotation {
            stamp_ns: stamp,
            kind: PointsAnnotation::LINE_LIST,
            points_px: lines,
            outline_color: palette_color(crate::palette::RESIDUAL, 0.8),
            outline_colors: Vec::new(),
            fill_color: palette_color(crate::palette::RESIDUAL, 0.8),
            thickness: 1.0,
        });
    }
    ann
}

/// The metadata record of episode `index`.
fn episode_metadata(ep: &Episode, index: usize, path: &Path) -> Result<Metadata, RecordingError> {
    let meta_json = serde_json::to_string(&ep.meta).map_err(|e| RecordingError::Encode {
        path: path.to_path_buf(),
        what: "episode metadata".into(),
        reason: e.to_string(),
    })?;
    let mut m = BTreeMap::new();
    m.insert("index".to_string(), index.to_string());
    m.insert("start_ns".to_string(), ep.stamps_ns[0].to_string());
    m.insert("end_ns".to_string(), ep.stamps_ns[ep.len() - 1].to_string());
    m.insert("steps".to_string(), ep.len().to_string());
    m.insert("task".to_string(), ep.meta.task.clone());
    m.insert("split".to_string(), ep.meta.split.to_string());
    m.insert("success".to_string(), ep.meta.success.to_string());
    m.insert("meta_json".to_string(), meta_json);
    Ok(Metadata {
        name: META_EPISODE.into(),
        metadata: m,
    })
}

impl ImageFormat {
    /// The format of encoded bytes, from their magic number.
    pub fn sniff(data: &[u8]) -> Option<Self> {
        if data.starts_with(b"\x89PNG") {
            Some(ImageFormat::Png)
        } else if data.starts_with(&[0xFF, 0xD8]) {
            Some(ImageFormat::Jpeg)
        } else {
            None
        }
    }
}
