//! Which topic carries which stream, and what to assume about a bag recorded
//! elsewhere: the topic map users write in a TOML file.

use serde::{Deserialize, Serialize};
use std::path::Path;

use super::episode::Split;

/// Topic names of the streams an episode is made of. An empty name turns a
/// stream off (for example `image = ""` for a bag whose frames you do not need).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TopicMap {
    /// `sensor_msgs/msg/JointState`, measured positions `q_t`.
    pub joint_states: String,
    /// `sensor_msgs/msg/JointState`, commanded targets `a_t` in `position`.
    pub joint_commands: String,
    /// `sensor_msgs/msg/CompressedImage`.
    pub image: String,
    /// `sensor_msgs/msg/CameraInfo`.
    pub camera_info: String,
    /// `kubm_msgs/msg/TrackedPoints`.
    pub tracks: String,
    /// `foxglove_msgs/msg/ImageAnnotations` (written for viewers, not read).
    pub annotations: String,
    /// `kubm_msgs/msg/FeatureVector`.
    pub features: String,
    /// `kubm_msgs/msg/EpisodeEvent` (written for viewers; events are read from metadata).
    pub events: String,
}

impl Default for TopicMap {
    fn default() -> Self {
        Self {
            joint_states: "/kubm/joint_states".into(),
            joint_commands: "/kubm/joint_commands".into(),
            image: "/kubm/camera/image/compressed".into(),
            camera_info: "/kubm/camera/camera_info".into(),
            tracks: "/kubm/camera/tracks".into(),
            annotations: "/kubm/camera/annotations".into(),
            features: "/kubm/features".into(),
            events: "/kubm/events".into(),
        }
    }
}

/// What to record about an episode read from a bag that has no kubm metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ForeignEpisode {
    /// Task name; the file stem when empty.
    pub task: String,
    /// Robot name; `unknown` when empty.
    pub robot: String,
    pub split: Split,
    /// Joints to keep, in this order; every joint of the first measured message when empty.
    pub joints: Vec<String>,
}

/// The topic-map file: `[topics]` and `[episode]` tables, both optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ReadConfig {
    pub topics: TopicMap,
    pub episode: ForeignEpisode,
}

impl ReadConfig {
    /// Loads a topic-map TOML file.
    pub fn load(path: &Path) -> Result<Self, super::RecordingError> {
        let text = std::fs::read_to_string(path).map_err(|source| super::RecordingError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses a topic map's text (`path`: where it came from, for errors).
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, super::RecordingError> {
        toml::from_str(text).map_err(|e| super::RecordingError::Config {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    }
}
