//! Episodes and recordings: the data model, the MCAP format kubm reads and
//! writes, and importers for data made elsewhere (ROS 2 bags, point tracks).

mod cdr;
mod episode;
pub mod indexed;
#[cfg(feature = "lerobot")]
pub mod lerobot;
mod mcap_guard;
pub mod msgs;
pub mod npy;
mod reader;
mod schema;
mod topics;
pub mod tracks;
pub mod transcode;
mod urdf;
mod writer;

use std::path::PathBuf;

pub use cdr::CdrError;
pub use episode::{
    CameraSpec, Episode, EpisodeEvent, EpisodeMeta, EventKind, Frame, ImageFormat, InvalidEpisode,
    JointSpec, Series, Split, Tracks,
};
pub use indexed::IndexedRecording;
pub use reader::{Recording, TopicSummary, read_recording, read_recording_bytes};
pub use topics::{EpisodeOverride, ForeignEpisode, ReadConfig, Segmentation, TopicMap};
pub use urdf::joint_limits;
pub use writer::{
    BASE_FRAME, CAMERA_FRAME, MONITOR_TOPIC, Overlay, RUN_SCHEMA, RUN_TOPIC, STORED_RUN_VERSION,
    StoredRun, TRACK_HIDDEN_COLOR, TRACK_VISIBLE_COLOR, encode_recording, write_recording,
    write_recording_annotated, write_recording_with,
};

/// Version of the episode layout inside our MCAP files.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the metadata record that marks a kubm recording.
pub const META_RECORDING: &str = "kubm.recording";
/// Name of the metadata record (one per episode) holding an episode's metadata.
pub const META_EPISODE: &str = "kubm.episode";

/// Why a recording could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{}: not a readable MCAP file: {cause}", path.display())]
    Mcap {
        path: PathBuf,
        cause: mcap::McapError,
    },
    #[error("{}: corrupt MCAP file: {reason}", path.display())]
    Corrupt { path: PathBuf, reason: String },
    #[error("{}: bad topic map: {reason}", path.display())]
    Config { path: PathBuf, reason: String },
    #[error("{}: topic `{topic}`: schema is `{found}`, expected {expected}", path.display())]
    Schema {
        path: PathBuf,
        topic: String,
        found: String,
        expected: String,
    },
    #[error("{}: topic `{topic}`: message {sequence} (log time {log_time_ns} ns): {reason}", path.display())]
    Message {
        path: PathBuf,
        topic: String,
        sequence: u32,
        log_time_ns: u64,
        reason: String,
    },
    #[error("{}: missing topic `{topic}` ({role}); set it in a topic map (--topic-map FILE)", path.display())]
    MissingTopic {
        path: PathBuf,
        topic: String,
        role: &'static str,
    },
    #[error("{}: metadata record `{record}`: {reason}", path.display())]
    Metadata {
        path: PathBuf,
        record: String,
        reason: String,
    },
    #[error("{}: episode {episode}: topic `{topic}`: {found} messages, expected {expected}", path.display())]
    Mismatch {
        path: PathBuf,
        episode: usize,
        topic: String,
        found: usize,
        expected: String,
    },
    #[error("{}: episode {episode}: {cause}", path.display())]
    Invalid {
        path: PathBuf,
        episode: usize,
        cause: InvalidEpisode,
    },
    #[error("{}: cannot encode {what}: {reason}", path.display())]
    Encode {
        path: PathBuf,
        what: String,
        reason: String,
    },
    #[error("{}: {reason}", path.display())]
    Tracks { path: PathBuf, reason: String },
}
