//! Reading a LeRobot v3.0 dataset into episodes: the episodes metadata says
//! where each episode's rows and video span are; state and action become
//! `q` and `a`, the camera's frames are decoded from the shared video file,
//! and what the dataset does not say (limits, intrinsics, success) is
//! reported rather than made up, unless kubm wrote the dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::columns::Table;
use super::info::{DatasetInfo, Feature, fill_template};
use super::{FEATURE_GOAL, FEATURE_POINTS, FEATURE_VISIBLE, KUBM_META, LeRobotError, video};
use crate::recording::{
    CameraSpec, Episode, EpisodeEvent, EpisodeMeta, Frame, ImageFormat, JointSpec, Series, Split,
    Tracks,
};

/// What to take from a dataset.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Feature holding measured joint positions `q_t`.
    pub state_key: String,
    /// Feature holding commanded joint targets `a_t` (same joints as the state).
    pub action_key: String,
    /// Camera feature (`video` or `image`); `None`: the first one the dataset has.
    pub camera_key: Option<String>,
    /// Import no frames at all.
    pub no_camera: bool,
    /// Feature holding each episode's goal (its first frame's value is the goal).
    pub goal_key: Option<String>,
    /// Episodes to read (`episode_index` values); all when `None`.
    pub episodes: Option<Vec<usize>>,
    /// Task name for every episode; the dataset's task text when `None`.
    pub task: Option<String>,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            state_key: "observation.state".into(),
            action_key: "action".into(),
            camera_key: None,
            no_camera: false,
            goal_key: None,
            episodes: None,
            task: None,
        }
    }
}

/// What an import found, for the command to report.
#[derive(Debug, Clone, Default)]
pub struct ImportSummary {
    pub episodes: usize,
    pub frames: usize,
    /// The camera feature whose frames were read.
    pub camera: Option<String>,
    /// What the dataset does not say and how it was filled in.
    pub notes: Vec<String>,
}

/// kubm's own notes on a dataset it wrote (`meta/kubm.json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub(super) struct KubmMeta {
    pub robot: String,
    pub joints: Vec<JointSpec>,
    pub camera: Option<CameraSpec>,
}

/// One row of `meta/episodes/*.parquet`.
struct EpisodeRow {
    index: usize,
    length: usize,
    tasks: Vec<String>,
    from_index: i64,
    data_file: (i64, i64),
    /// Video chunk and file, and the episode's start in that file.
    video: Option<((i64, i64), f64)>,
    seed: Option<u64>,
    split: Option<String>,
    success: Option<bool>,
    events: Option<String>,
}

/// Reads the episodes of the dataset at `root`.
pub fn import_dataset(
    root: &Path,
    opts: &ImportOptions,
) -> Result<(Vec<Episode>, ImportSummary), LeRobotError> {
    let info = DatasetInfo::load(root)?;
    let info_path = info.path();
    let state = numeric_vector(&info, &opts.state_key, "--state")?;
    let action = numeric_vector(&info, &opts.action_key, "--action")?;
    if state.width() != action.width() {
        return Err(LeRobotError::invalid(
            &info_path,
            format!("features.{}.shape", opts.action_key),
            format!(
                "{} values like `{}` (kubm's commands are joint position targets of the measured joints), found {}; \
                 pick the feature that holds position targets with --action",
                state.width(),
                opts.state_key,
                action.width()
            ),
        ));
    }
    let mut summary = ImportSummary::default();
    let kubm_meta = read_kubm_meta(root)?;
    let joints = joints_of(
        state,
        action,
        kubm_meta.as_ref(),
        state.width(),
        &mut summary,
    );
    let camera_key = pick_camera(&info, opts)?;
    let camera_feature = camera_key.as_ref().map(|k| &info.features[k]);
    let goal_key = match &opts.goal_key {
        Some(k) => {
            numeric_vector(&info, k, "--goal")?;
            Some(k.clone())
        }
        None => info
            .features
            .contains_key(FEATURE_GOAL)
            .then(|| FEATURE_GOAL.to_string()),
    };
    let rows = read_episode_rows(&info, camera_key.as_deref())?;
    let tasks = read_tasks(root)?;
    let selected: Vec<&EpisodeRow> = match &opts.episodes {
        None => rows.iter().collect(),
        Some(want) => want
            .iter()
            .map(|&e| {
                rows.iter().find(|r| r.index == e).ok_or_else(|| {
                    LeRobotError::invalid(
                        root.join("meta/episodes"),
                        "episode_index",
                        format!(
                            "episode {e} (the dataset has {} episodes, indices {}..={})",
                            rows.len(),
                            rows.first().map_or(0, |r| r.index),
                            rows.last().map_or(0, |r| r.index)
                        ),
                    )
                })
            })
            .collect::<Result<_, _>>()?,
    };

    let mut wanted: Vec<&str> = vec![
        "episode_index",
        "frame_index",
        "timestamp",
        "index",
        "task_index",
        "next.success",
        FEATURE_POINTS,
        FEATURE_VISIBLE,
        &opts.state_key,
        &opts.action_key,
    ];
    if let Some(g) = &goal_key {
        wanted.push(g);
    }
    if let (Some(k), Some(f)) = (&camera_key, camera_feature)
        && f.dtype == "image"
    {
        wanted.push(k);
    }
    let mut data_files: BTreeMap<(i64, i64), DataFile> = BTreeMap::new();
    let mut video_sizes: BTreeMap<PathBuf, (u32, u32)> = BTreeMap::new();
    let mut episodes = Vec::with_capacity(selected.len());
    let mut next_start_ns: u64 = 1_000_000_000;
    let mut unknown_success = 0;
    for row in selected {
        let path = data_path(&info, row.data_file)?;
        let file = match data_files.entry(row.data_file) {
            std::collections::btree_map::Entry::Occupied(t) => t.into_mut(),
            std::collections::btree_map::Entry::Vacant(slot) => {
                slot.insert(DataFile::read(&path, &wanted)?)
            }
        };
        let file = &*file;
        let table = &file.table;
        let picked = file.rows_of(row)?;
        let ep_err = |cause| LeRobotError::Episode {
            path: path.clone(),
            episode: row.index,
            cause,
        };
        let (w, st) = table.numbers(&opts.state_key)?;
        let q = take_rows(w, st, &picked);
        let (w, ac) = table.numbers(&opts.action_key)?;
        let a = take_rows(w, ac, &picked);
        let (_, ts) = table.numbers("timestamp")?;
        let stamps_ns = stamps(ts, &picked, next_start_ns, &path, row.index)?;
        next_start_ns = stamps_ns.last().copied().unwrap_or(next_start_ns) + 1_000_000_000;

        let mut frames = Vec::new();
        let mut frame_size = None;
        if let (Some(key), Some(feature)) = (&camera_key, camera_feature) {
            if feature.dtype == "image" {
                let images = table.images(key)?;
                for (i, &r) in picked.iter().enumerate() {
                    frames.push(frame_of_bytes(&images[r], &path, key, i)?);
                }
                if let Some(f) = frames.first() {
                    frame_size = f.decode_rgb().ok().map(|im| (im.width(), im.height()));
                }
            } else {
                let ((chunk, file), from_secs) = row.video.ok_or_else(|| {
                    LeRobotError::invalid(
                        root.join("meta/episodes"),
                        format!("videos/{key}/from_timestamp"),
                        format!("the span of episode {} in its video", row.index),
                    )
                })?;
                let vpath = video_path(&info, key, (chunk, file))?;
                let size = match video_sizes.get(&vpath) {
                    Some(s) => *s,
                    None => {
                        let s = video::probe_size(&vpath)?;
                        video_sizes.insert(vpath.clone(), s);
                        s
                    }
                };
                let decoded = video::decode_rgb(&vpath, from_secs, info.fps, row.length, size)?;
                if decoded.len() < row.length {
                    return Err(LeRobotError::invalid(
                        &vpath,
                        format!("videos/{key}"),
                        format!(
                            "{} frames of episode {} from {from_secs:.3} s, found {} (the video is shorter than the episode)",
                            row.length,
                            row.index,
                            decoded.len()
                        ),
                    ));
                }
                for rgb in &decoded {
                    frames.push(Frame::png_from_rgb(rgb, size.0, size.1).map_err(|e| {
                        LeRobotError::invalid(&vpath, "frame", format!("an encodable image ({e})"))
                    })?);
                }
                frame_size = Some(size);
            }
        }

        let tracks = tracks_of(table, &picked, &path)?;
        let goal = match &goal_key {
            Some(g) => {
                let (w, data) = table.numbers(g)?;
                picked.first().map(|&r| data[r * w..(r + 1) * w].to_vec())
            }
            None => None,
        };
        let success = if table.has("next.success") {
            let (_, s) = table.numbers("next.success")?;
            picked.iter().any(|&r| s[r] != 0.0)
        } else if let Some(s) = row.success {
            s
        } else {
            unknown_success += 1;
            false
        };
        let task_text = if table.has("task_index") {
            let ti = table.indices("task_index")?;
            picked
                .first()
                .and_then(|&r| tasks.get(&ti[r]).cloned())
                .or_else(|| row.tasks.first().cloned())
        } else {
            row.tasks.first().cloned()
        };
        let split = match row.split.as_deref() {
            Some("test") => Split::Test,
            Some(_) => Split::Train,
            None => match info.split_of(row.index) {
                Some("test") | Some("val") | Some("validation") => Split::Test,
                _ => Split::Train,
            },
        };
        let events: Vec<EpisodeEvent> = match &row.events {
            Some(text) if !text.is_empty() => serde_json::from_str(text).map_err(|e| {
                LeRobotError::invalid(
                    root.join("meta/episodes"),
                    format!("kubm/events[episode {}]", row.index),
                    format!("a JSON list of events ({e})"),
                )
            })?,
            _ => Vec::new(),
        };
        let camera = frame_size.map(|(w, h)| {
            kubm_meta
                .as_ref()
                .and_then(|m| m.camera.clone())
                .filter(|c| (c.width_px, c.height_px) == (w, h))
                .unwrap_or_else(|| nominal_camera(w, h))
        });
        let meta = EpisodeMeta {
            task: opts
                .task
                .clone()
                .or(task_text)
                .unwrap_or_else(|| "lerobot".into()),
            robot: kubm_meta
                .as_ref()
                .map(|m| m.robot.clone())
                .or_else(|| info.robot_type.clone())
                .filter(|r| !r.is_empty())
                .unwrap_or_else(|| "unknown".into()),
            joints: joints.clone(),
            dt_secs: 1.0 / info.fps,
            camera,
            goal,
            split,
            seed: row.seed.unwrap_or(row.index as u64),
            success,
            events,
        };
        let ep = Episode {
            meta,
            stamps_ns,
            q,
            a,
            frames,
            tracks,
            features: None,
        };
        ep.validate().map_err(ep_err)?;
        summary.frames += ep.len();
        episodes.push(ep);
    }
    summary.episodes = episodes.len();
    summary.camera = camera_key;
    if unknown_success > 0 {
        summary.notes.push(format!(
            "{unknown_success} episode(s) have no `next.success` column: recorded as not successful"
        ));
    }
    if summary.camera.is_some() && kubm_meta.as_ref().and_then(|m| m.camera.as_ref()).is_none() {
        summary.notes.push(
            "no camera intrinsics in a LeRobot dataset: a nominal pinhole (focal length = image width, centred) is recorded"
                .into(),
        );
    }
    Ok((episodes, summary))
}

/// A numeric feature with one axis (`flag`: the option that picks another).
fn numeric_vector<'a>(
    info: &'a DatasetInfo,
    key: &str,
    flag: &str,
) -> Result<&'a Feature, LeRobotError> {
    let f = info.feature(key, flag)?;
    let numeric = !matches!(f.dtype.as_str(), "video" | "image" | "string" | "language");
    if !numeric || f.shape.len() != 1 || f.shape[0] == 0 {
        return Err(LeRobotError::invalid(
            info.path(),
            format!("features.{key}"),
            format!(
                "a numeric vector (dtype float32/float64/int, shape [n]), found dtype {} shape {:?}",
                f.dtype, f.shape
            ),
        ));
    }
    Ok(f)
}

fn read_kubm_meta(root: &Path) -> Result<Option<KubmMeta>, LeRobotError> {
    let path = root.join(KUBM_META);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| {
            LeRobotError::invalid(&path, "kubm.json", format!("kubm's dataset notes ({e})"))
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(cause) => Err(LeRobotError::Io { path, cause }),
    }
}

fn joints_of(
    state: &Feature,
    action: &Feature,
    kubm: Option<&KubmMeta>,
    width: usize,
    summary: &mut ImportSummary,
) -> Vec<JointSpec> {
    if let Some(m) = kubm.filter(|m| m.joints.len() == width) {
        return m.joints.clone();
    }
    let names = state
        .names
        .clone()
        .filter(|n| n.len() == width)
        .or_else(|| action.names.clone().filter(|n| n.len() == width))
        .unwrap_or_else(|| {
            summary
                .notes
                .push("the state has no joint names: named joint_0, joint_1, ...".into());
            (0..width).map(|i| format!("joint_{i}")).collect()
        });
    summary
        .notes
        .push("no joint limits in a LeRobot dataset: limits left unknown".into());
    names
        .into_iter()
        .map(|name| JointSpec {
            name,
            lower: None,
            upper: None,
        })
        .collect()
}

fn pick_camera(info: &DatasetInfo, opts: &ImportOptions) -> Result<Option<String>, LeRobotError> {
    if opts.no_camera {
        return Ok(None);
    }
    match &opts.camera_key {
        Some(k) => {
            let f = info.feature(k, "--camera")?;
            if !f.is_visual() {
                return Err(LeRobotError::invalid(
                    info.path(),
                    format!("features.{k}.dtype"),
                    format!("video or image, found {}", f.dtype),
                ));
            }
            Ok(Some(k.clone()))
        }
        None => Ok(info
            .features
            .iter()
            .find(|(_, f)| f.is_visual())
            .map(|(k, _)| k.clone())),
    }
}

fn read_episode_rows(
    info: &DatasetInfo,
    camera: Option<&str>,
) -> Result<Vec<EpisodeRow>, LeRobotError> {
    let dir = info.root.join("meta").join("episodes");
    let files = parquet_files(&dir)?;
    if files.is_empty() {
        return Err(LeRobotError::invalid(
            &dir,
            "meta/episodes",
            "chunk-*/file-*.parquet files (one row per episode)",
        ));
    }
    let video_cols = camera.map(|k| {
        [
            format!("videos/{k}/chunk_index"),
            format!("videos/{k}/file_index"),
            format!("videos/{k}/from_timestamp"),
        ]
    });
    let mut wanted: Vec<&str> = vec![
        "episode_index",
        "length",
        "tasks",
        "dataset_from_index",
        "dataset_to_index",
        "data/chunk_index",
        "data/file_index",
        "kubm/seed",
        "kubm/split",
        "kubm/success",
        "kubm/events",
    ];
    if let Some(v) = &video_cols {
        wanted.extend(v.iter().map(String::as_str));
    }
    let mut rows = Vec::new();
    for file in files {
        let t = Table::read(&file, &wanted)?;
        let idx = t.indices("episode_index")?;
        let len = t.indices("length")?;
        let from = t.indices("dataset_from_index")?;
        let to = t.indices("dataset_to_index")?;
        let dc = t.indices("data/chunk_index")?;
        let df = t.indices("data/file_index")?;
        let tasks = t.string_lists("tasks").ok();
        let seeds = t.indices("kubm/seed").ok();
        let splits = t.strings("kubm/split").ok();
        let success = t.numbers("kubm/success").ok();
        let events = t.strings("kubm/events").ok();
        let video = match &video_cols {
            Some([c, f, from_ts]) if info.features[camera.unwrap_or_default()].dtype == "video" => {
                let (_, ts) = t.numbers(from_ts)?;
                Some((t.indices(c)?, t.indices(f)?, ts.to_vec()))
            }
            _ => None,
        };
        for r in 0..t.rows {
            let bad = |field: &str, expected: String| {
                LeRobotError::invalid(&file, format!("{field}[row {r}]"), expected)
            };
            if idx[r] < 0 || len[r] < 0 {
                return Err(bad(
                    "episode_index",
                    "non-negative indices and lengths".into(),
                ));
            }
            if to[r] - from[r] != len[r] {
                return Err(bad(
                    "dataset_to_index",
                    format!(
                        "dataset_from_index + length = {} (mismatched lengths), found {}",
                        from[r] + len[r],
                        to[r]
                    ),
                ));
            }
            rows.push(EpisodeRow {
                index: idx[r] as usize,
                length: len[r] as usize,
                tasks: tasks.map(|t| t[r].clone()).unwrap_or_default(),
                from_index: from[r],
                data_file: (dc[r], df[r]),
                video: video.as_ref().map(|(c, f, ts)| ((c[r], f[r]), ts[r])),
                seed: seeds.as_ref().map(|s| s[r] as u64),
                split: splits.map(|s| s[r].clone()),
                success: success.map(|(_, s)| s[r] != 0.0),
                events: events.map(|e| e[r].clone()),
            });
        }
    }
    rows.sort_by_key(|r| r.index);
    Ok(rows)
}

/// `task_index` to task text from `meta/tasks.parquet` (empty when absent).
fn read_tasks(root: &Path) -> Result<BTreeMap<i64, String>, LeRobotError> {
    let path = root.join("meta").join("tasks.parquet");
    if !path.is_file() {
        return Ok(BTreeMap::new());
    }
    // pandas stores the index (the task text) as a column named `task`,
    // or `__index_level_0__` when unnamed.
    let t = Table::read(&path, &["task_index", "task", "__index_level_0__"])?;
    let idx = t.indices("task_index")?;
    let text = t
        .strings("task")
        .or_else(|_| t.strings("__index_level_0__"))?;
    Ok(idx.into_iter().zip(text.iter().cloned()).collect())
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, LeRobotError> {
    let mut out = Vec::new();
    let chunks = match std::fs::read_dir(dir) {
        Ok(c) => c,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(cause) => {
            return Err(LeRobotError::Io {
                path: dir.to_path_buf(),
                cause,
            });
        }
    };
    for chunk in chunks {
        let chunk = chunk.map_err(LeRobotError::io(dir))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(LeRobotError::io(&chunk))? {
            let f = f.map_err(LeRobotError::io(&chunk))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn data_path(info: &DatasetInfo, (chunk, file): (i64, i64)) -> Result<PathBuf, LeRobotError> {
    let (c, f) = (chunk.to_string(), file.to_string());
    fill_template(&info.data_path, &[("chunk_index", &c), ("file_index", &f)])
        .map(|p| info.root.join(p))
        .ok_or_else(|| {
            LeRobotError::invalid(
                info.path(),
                "data_path",
                "a template with {chunk_index} and {file_index} fields",
            )
        })
}

fn video_path(
    info: &DatasetInfo,
    key: &str,
    (chunk, file): (i64, i64),
) -> Result<PathBuf, LeRobotError> {
    let (c, f) = (chunk.to_string(), file.to_string());
    info.video_path
        .as_deref()
        .and_then(|t| {
            fill_template(
                t,
                &[("video_key", key), ("chunk_index", &c), ("file_index", &f)],
            )
        })
        .map(|p| info.root.join(p))
        .ok_or_else(|| {
            LeRobotError::invalid(
                info.path(),
                "video_path",
                "a template with {video_key}, {chunk_index} and {file_index} fields",
            )
        })
}

/// A data file read once: its table and its rows grouped by episode.
struct DataFile {
    table: Table,
    by_episode: BTreeMap<i64, Vec<usize>>,
    frame_index: Option<Vec<i64>>,
    global_index: Option<Vec<i64>>,
}

impl DataFile {
    fn read(path: &Path, wanted: &[&str]) -> Result<Self, LeRobotError> {
        let table = Table::read(path, wanted)?;
        let mut by_episode: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
        for (r, e) in table.indices("episode_index")?.into_iter().enumerate() {
            by_episode.entry(e).or_default().push(r);
        }
        let optional = |name: &str| table.has(name).then(|| table.indices(name)).transpose();
        let frame_index = optional("frame_index")?;
        let global_index = optional("index")?;
        Ok(Self {
            table,
            by_episode,
            frame_index,
            global_index,
        })
    }

    /// The rows of an episode, in frame order, checked against its metadata.
    fn rows_of(&self, row: &EpisodeRow) -> Result<Vec<usize>, LeRobotError> {
        let path = &self.table.path;
        let mut picked = self
            .by_episode
            .get(&(row.index as i64))
            .cloned()
            .unwrap_or_default();
        if let Some(fi) = &self.frame_index {
            picked.sort_by_key(|&r| fi[r]);
            if let Some((k, &r)) = picked
                .iter()
                .enumerate()
                .find(|(k, r)| fi[**r] != *k as i64)
            {
                return Err(LeRobotError::invalid(
                    path,
                    format!("frame_index[row {r}]"),
                    format!(
                        "{k} (frames 0, 1, ... of episode {}), found {}",
                        row.index, fi[r]
                    ),
                ));
            }
        }
        if picked.len() != row.length {
            return Err(LeRobotError::invalid(
                path,
                "episode_index",
                format!(
                    "{} rows of episode {} as meta/episodes says (mismatched lengths), found {}",
                    row.length,
                    row.index,
                    picked.len()
                ),
            ));
        }
        if let (Some(gi), Some(&first)) = (&self.global_index, picked.first())
            && gi[first] != row.from_index
        {
            return Err(LeRobotError::invalid(
                path,
                format!("index[row {first}]"),
                format!(
                    "{} (dataset_from_index of episode {}), found {}",
                    row.from_index, row.index, gi[first]
                ),
            ));
        }
        Ok(picked)
    }
}

fn take_rows(width: usize, data: &[f64], rows: &[usize]) -> Series {
    let mut s = Series::new(width);
    for &r in rows {
        s.push(&data[r * width..(r + 1) * width]);
    }
    s
}

fn stamps(
    ts: &[f64],
    rows: &[usize],
    start_ns: u64,
    path: &Path,
    episode: usize,
) -> Result<Vec<u64>, LeRobotError> {
    let t0 = rows.first().map_or(0.0, |&r| ts[r]);
    let mut out = Vec::with_capacity(rows.len());
    for &r in rows {
        let rel = ts[r] - t0;
        let ns = (rel * 1e9).round();
        if !ns.is_finite() || ns < 0.0 || out.last().is_some_and(|&l| start_ns + ns as u64 <= l) {
            return Err(LeRobotError::invalid(
                path,
                format!("timestamp[row {r}]"),
                format!(
                    "times increasing within episode {episode}, found {} after {}",
                    ts[r],
                    out.last().map_or(t0, |&l| (l - start_ns) as f64 / 1e9 + t0)
                ),
            ));
        }
        out.push(start_ns + ns as u64);
    }
    Ok(out)
}

fn tracks_of(table: &Table, rows: &[usize], path: &Path) -> Result<Option<Tracks>, LeRobotError> {
    if !table.has(FEATURE_POINTS) {
        return Ok(None);
    }
    let (pw, points) = table.numbers(FEATURE_POINTS)?;
    let n = pw / 2;
    let (vw, visible) = if table.has(FEATURE_VISIBLE) {
        let (w, v) = table.numbers(FEATURE_VISIBLE)?;
        (w, Some(v))
    } else {
        (n, None)
    };
    if pw % 2 != 0 || vw != n {
        return Err(LeRobotError::invalid(
            path,
            FEATURE_POINTS,
            format!(
                "2 values per point and {FEATURE_VISIBLE} one per point, found widths {pw} and {vw}"
            ),
        ));
    }
    let mut t = Tracks {
        n_points: n,
        points_px: Vec::with_capacity(rows.len() * n),
        visible: Vec::with_capacity(rows.len() * n),
    };
    for &r in rows {
        for k in 0..n {
            t.points_px.push([
                points[r * pw + 2 * k] as f32,
                points[r * pw + 2 * k + 1] as f32,
            ]);
            t.visible.push(visible.is_none_or(|v| v[r * n + k] != 0.0));
        }
    }
    Ok(Some(t))
}

fn frame_of_bytes(bytes: &[u8], path: &Path, key: &str, i: usize) -> Result<Frame, LeRobotError> {
    let format = if bytes.starts_with(b"\x89PNG") {
        ImageFormat::Png
    } else if bytes.starts_with(&[0xFF, 0xD8]) {
        ImageFormat::Jpeg
    } else {
        return Err(LeRobotError::invalid(
            path,
            format!("{key}[frame {i}]"),
            "PNG or JPEG bytes",
        ));
    };
    Ok(Frame {
        format,
        data: bytes.to_vec(),
    })
}

/// A pinhole of the image's size, centred, with a focal length of one image width.
fn nominal_camera(w: u32, h: u32) -> CameraSpec {
    CameraSpec {
        width_px: w,
        height_px: h,
        fx_px: f64::from(w),
        fy_px: f64::from(w),
        cx_px: f64::from(w) / 2.0,
        cy_px: f64::from(h) / 2.0,
    }
}
