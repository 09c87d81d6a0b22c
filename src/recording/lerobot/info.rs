//! `meta/info.json`: what a dataset holds (features with dtype, shape and
//! names), its frame rate, splits and the templates of its file paths.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::{CODEBASE_VERSION, LeRobotError};

/// One feature of `info.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `float32`, `int64`, `bool`, `string`, `video`, `image`, ...
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Channel names (joint names for state and action); `None` where not given.
    pub names: Option<Vec<String>>,
}

impl Feature {
    /// Values per frame (the product of the shape).
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_visual(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }
}

/// A dataset's `meta/info.json`, checked.
#[derive(Debug, Clone)]
pub struct DatasetInfo {
    /// The dataset's folder.
    pub root: PathBuf,
    pub fps: f64,
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    /// `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
    pub data_path: String,
    /// `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`.
    pub video_path: Option<String>,
    pub features: BTreeMap<String, Feature>,
    /// Split name to episode range `[start, end)`.
    pub splits: BTreeMap<String, (usize, usize)>,
}

impl DatasetInfo {
    /// Reads and checks `root/meta/info.json`.
    pub fn load(root: &Path) -> Result<Self, LeRobotError> {
        let path = root.join("meta").join("info.json");
        if !root.is_dir() {
            return Err(LeRobotError::invalid(
                root,
                "dataset",
                "a LeRobot dataset folder (with meta/info.json)",
            ));
        }
        let text = std::fs::read_to_string(&path).map_err(|cause| {
            if cause.kind() == std::io::ErrorKind::NotFound {
                LeRobotError::invalid(
                    &path,
                    "meta/info.json",
                    "a file: every LeRobot dataset has one (is this the dataset's root folder?)",
                )
            } else {
                LeRobotError::Io {
                    path: path.clone(),
                    cause,
                }
            }
        })?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| LeRobotError::invalid(&path, "info.json", format!("JSON ({e})")))?;
        Self::from_json(&v, root, &path)
    }

    fn from_json(v: &Value, root: &Path, path: &Path) -> Result<Self, LeRobotError> {
        let bad = |field: &str, expected: &str| LeRobotError::invalid(path, field, expected);
        let version = v
            .get("codebase_version")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("codebase_version", "a string such as \"v3.0\""))?;
        if version != CODEBASE_VERSION {
            let hint = if version.starts_with("v2") {
                format!(
                    "\"{CODEBASE_VERSION}\", found \"{version}\": convert it first with LeRobot's \
                     `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=... --root=...` \
                     (v2 datasets keep one file per episode and their episodes in JSON lines)"
                )
            } else {
                format!("\"{CODEBASE_VERSION}\", found \"{version}\"")
            };
            return Err(bad("codebase_version", &hint));
        }
        let fps = v
            .get("fps")
            .and_then(Value::as_f64)
            .filter(|f| f.is_finite() && *f > 0.0)
            .ok_or_else(|| bad("fps", "a positive number of frames per second"))?;
        let robot_type = v
            .get("robot_type")
            .and_then(Value::as_str)
            .map(str::to_string);
        let total_episodes =
            v.get("total_episodes")
                .and_then(Value::as_u64)
                .ok_or_else(|| bad("total_episodes", "a whole number"))? as usize;
        let data_path = v
            .get("data_path")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("data_path", "a path template string"))?
            .to_string();
        let video_path = v
            .get("video_path")
            .and_then(Value::as_str)
            .map(str::to_string);
        let raw = v
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("features", "an object of features"))?;
        let mut features = BTreeMap::new();
        for (key, f) in raw {
            features.insert(key.clone(), feature(f, key, path)?);
        }
        let mut splits = BTreeMap::new();
        if let Some(s) = v.get("splits").and_then(Value::as_object) {
            for (name, range) in s {
                let field = format!("splits.{name}");
                let text = range
                    .as_str()
                    .ok_or_else(|| bad(&field, "a range string \"start:end\""))?;
                let parsed = text
                    .split_once(':')
                    .and_then(|(a, b)| Some((a.trim().parse().ok()?, b.trim().parse().ok()?)))
                    .filter(|(a, b): &(usize, usize)| a <= b)
                    .ok_or_else(|| {
                        bad(&field, &format!("a range \"start:end\", found \"{text}\""))
                    })?;
                splits.insert(name.clone(), parsed);
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            fps,
            robot_type,
            total_episodes,
            data_path,
            video_path,
            features,
            splits,
        })
    }

    /// `meta/info.json`'s path, for errors.
    pub fn path(&self) -> PathBuf {
        self.root.join("meta").join("info.json")
    }

    /// A feature that must exist (`flag`: the option that picks another).
    pub fn feature(&self, key: &str, flag: &str) -> Result<&Feature, LeRobotError> {
        self.features.get(key).ok_or_else(|| {
            let known: Vec<&str> = self.features.keys().map(String::as_str).collect();
            LeRobotError::invalid(
                self.path(),
                format!("features.{key}"),
                format!(
                    "a feature named `{key}` (choose another with {flag}); the dataset has {}",
                    known.join(", ")
                ),
            )
        })
    }

    /// The split an episode belongs to by `splits` (`None` when none lists it).
    pub fn split_of(&self, episode: usize) -> Option<&str> {
        self.splits
            .iter()
            .find(|(_, (a, b))| (*a..*b).contains(&episode))
            .map(|(name, _)| name.as_str())
    }
}

fn feature(f: &Value, key: &str, path: &Path) -> Result<Feature, LeRobotError> {
    let bad = |field: &str, expected: &str| {
        LeRobotError::invalid(path, format!("features.{key}.{field}"), expected)
    };
    let dtype = f
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("dtype", "a string (float32, int64, video, ...)"))?
        .to_string();
    let shape = f
        .get("shape")
        .and_then(Value::as_array)
        .and_then(|s| {
            s.iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| bad("shape", "a list of whole numbers"))?;
    // `names` is a list, a one-entry object of lists ({"motors": [...]}) in
    // older datasets, or null.
    let names = match f.get("names") {
        Some(Value::Array(a)) => Some(flat_names(a)),
        Some(Value::Object(o)) if o.len() == 1 => o
            .values()
            .next()
            .and_then(Value::as_array)
            .map(|a| flat_names(a)),
        _ => None,
    };
    Ok(Feature {
        dtype,
        shape,
        names,
    })
}

fn flat_names(a: &[Value]) -> Vec<String> {
    a.iter()
        .map(|n| match n {
            Value::String(s) => s.clone(),
            other => other.to_string(),
        })
        .collect()
}

/// Fills a path template the way Python's `str.format` does for the fields
/// LeRobot uses (`{chunk_index:03d}`, `{file_index:03d}`, `{video_key}`).
pub(super) fn fill_template(template: &str, fields: &[(&str, &str)]) -> Option<String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}')? + open;
        let spec = &rest[open + 1..close];
        let (name, format) = spec.split_once(':').unwrap_or((spec, ""));
        let value = fields.iter().find(|(n, _)| *n == name)?.1;
        match format {
            "" => out.push_str(value),
            f => {
                let width: usize = f.strip_suffix('d')?.trim_start_matches('0').parse().ok()?;
                out.push_str(&format!("{value:0>width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::fill_template;

    #[test]
    fn templates_fill_like_python() {
        assert_eq!(
            fill_template(
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                &[
                    ("video_key", "cam"),
                    ("chunk_index", "2"),
                    ("file_index", "17")
                ]
            )
            .as_deref(),
            Some("videos/cam/chunk-002/file-017.mp4")
        );
        assert_eq!(fill_template("a/{missing}.parquet", &[]), None);
        assert_eq!(fill_template("a/{x:3s}", &[("x", "1")]), None);
    }
}
