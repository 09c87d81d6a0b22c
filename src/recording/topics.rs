//! Which topic carries which stream, and what to assume about a bag recorded
//! elsewhere: the topic map users write in a TOML file.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
    /// `std_msgs/msg/Float64MultiArray`: a bag's task goal, read for each
    /// episode from the last message at or before its first step (or its
    /// first message); off when empty (kubm keeps goals in its metadata).
    pub goal: String,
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
            goal: String::new(),
        }
    }
}

/// What to record about the episodes of a bag that has no kubm metadata.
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
    /// Task goal of every episode (a `[[episodes]]` entry gives one episode its own).
    pub goal: Option<Vec<f64>>,
    /// Whether the episodes succeeded (default: not known, recorded as false).
    pub success: Option<bool>,
    /// Seed of the episodes (default: the episode's index in the bag).
    pub seed: Option<u64>,
    /// URDF whose `<limit lower= upper=>` give the joints' limits (a path
    /// relative to the topic map's folder).
    pub urdf: Option<PathBuf>,
    /// Joint limits `name = [lower, upper]`, over the URDF's.
    pub limits: BTreeMap<String, [f64; 2]>,
}

/// How one bag is cut into episodes: at most one of the three rules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Segmentation {
    /// A new episode where the steps are more than this far apart.
    pub gap_secs: Option<f64>,
    /// A new episode at each message on this topic (any type; its stamps only).
    pub marker_topic: String,
    /// Episodes as `[start, end]` seconds from the bag's first step, ends included.
    pub ranges_secs: Vec<[f64; 2]>,
}

impl Segmentation {
    pub fn is_set(&self) -> bool {
        self.gap_secs.is_some() || !self.marker_topic.is_empty() || !self.ranges_secs.is_empty()
    }
}

/// What one episode of a bag (by its index in the bag) says over `[episode]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeOverride {
    pub index: usize,
    pub task: Option<String>,
    pub split: Option<Split>,
    pub goal: Option<Vec<f64>>,
    pub success: Option<bool>,
    pub seed: Option<u64>,
}

/// The topic-map file: `[topics]`, `[episode]`, `[segment]` and
/// `[[episodes]]`, all optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ReadConfig {
    pub topics: TopicMap,
    pub episode: ForeignEpisode,
    pub segment: Segmentation,
    pub episodes: Vec<EpisodeOverride>,
}

impl ReadConfig {
    /// Loads a topic-map TOML file, with the limits of the URDF it names.
    pub fn load(path: &Path) -> Result<Self, super::RecordingError> {
        let text = std::fs::read_to_string(path).map_err(|source| super::RecordingError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        let mut cfg = Self::from_toml(&text, path)?;
        if let Some(urdf) = &cfg.episode.urdf {
            let file = path.parent().unwrap_or(Path::new(".")).join(urdf);
            let mut limits = super::urdf::joint_limits(&file)?;
            // The topic map's own limits win over the URDF's.
            limits.extend(std::mem::take(&mut cfg.episode.limits));
            cfg.episode.limits = limits;
            cfg.episode.urdf = None;
        }
        cfg.check(path)?;
        Ok(cfg)
    }

    /// Parses a topic map's text (`path`: where it came from, for errors).
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, super::RecordingError> {
        let cfg: Self = toml::from_str(text).map_err(|e| super::RecordingError::Config {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        cfg.check(path)?;
        Ok(cfg)
    }

    /// Every number finite, every limit ordered, at most one way to cut a bag.
    fn check(&self, path: &Path) -> Result<(), super::RecordingError> {
        let bad = |reason: String| {
            Err(super::RecordingError::Config {
                path: path.to_path_buf(),
                reason,
            })
        };
        for (name, [lo, hi]) in &self.episode.limits {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return bad(format!(
                    "[episode] limits.{name}: expected finite [lower, upper] with lower <= upper, found [{lo}, {hi}]"
                ));
            }
        }
        let goals = std::iter::once(("[episode] goal".to_string(), &self.episode.goal)).chain(
            self.episodes
                .iter()
                .map(|o| (format!("[[episodes]] index {} goal", o.index), &o.goal)),
        );
        for (what, goal) in goals {
            if let Some(g) = goal
                && (g.is_empty() || g.iter().any(|x| !x.is_finite()))
            {
                return bad(format!(
                    "{what}: expected a non-empty list of finite numbers, found {g:?}"
                ));
            }
        }
        let seg = &self.segment;
        let rules = usize::from(seg.gap_secs.is_some())
            + usize::from(!seg.marker_topic.is_empty())
            + usize::from(!seg.ranges_secs.is_empty());
        if rules > 1 {
            return bad("[segment]: give one of gap_secs, marker_topic and ranges_secs".into());
        }
        if let Some(g) = seg.gap_secs
            && !(g.is_finite() && g > 0.0)
        {
            return bad(format!(
                "[segment] gap_secs: expected a positive number of seconds, found {g}"
            ));
        }
        for (i, [a, b]) in seg.ranges_secs.iter().enumerate() {
            if !(a.is_finite() && b.is_finite() && *a >= 0.0 && a <= b) {
                return bad(format!(
                    "[segment] ranges_secs[{i}]: expected [start, end] with 0 <= start <= end, found [{a}, {b}]"
                ));
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for o in &self.episodes {
            if !seen.insert(o.index) {
                return bad(format!("[[episodes]]: index {} is given twice", o.index));
            }
        }
        Ok(())
    }

    /// `[[episodes]]`'s entry for the bag's episode `index`.
    pub fn override_for(&self, index: usize) -> Option<&EpisodeOverride> {
        self.episodes.iter().find(|o| o.index == index)
    }
}
