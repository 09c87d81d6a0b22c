//! Writing episodes as a LeRobot v3.0 dataset: one data file, one video file
//! per dataset (AV1 by default, as LeRobot encodes), the episodes, tasks and
//! statistics metadata, and kubm's extras (tracked points as per-frame
//! features; joint limits, intrinsics, seeds, splits and events beside them).
//! The dataset is built in a temporary folder and renamed into place whole.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use super::read::KubmMeta;
use super::video::{self, VideoCodec};
use super::{
    CODEBASE_VERSION, FEATURE_GOAL, FEATURE_POINTS, FEATURE_VISIBLE, KUBM_META, LeRobotError,
};
use crate::recording::{Episode, Split};

const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";

/// How to write a dataset.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub codec: VideoCodec,
    /// Feature name of the camera's video.
    pub camera_key: String,
    /// Write no video even when the episodes have frames.
    pub no_video: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            codec: VideoCodec::Av1,
            camera_key: "observation.images.camera".into(),
            no_video: false,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, Default)]
pub struct ExportSummary {
    pub episodes: usize,
    pub frames: usize,
    /// Frames encoded into the video.
    pub video_frames: usize,
    pub fps: u32,
    /// Per-frame features written (besides LeRobot's own index columns).
    pub features: Vec<String>,
    /// What could not be carried over, and why.
    pub notes: Vec<String>,
}

/// Writes `episodes` as a LeRobot v3.0 dataset at `out` (a folder that must
/// not exist yet).
pub fn export_dataset(
    episodes: &[Episode],
    out: &Path,
    opts: &ExportOptions,
) -> Result<ExportSummary, LeRobotError> {
    let first = episodes
        .first()
        .ok_or_else(|| LeRobotError::invalid(out, "episodes", "at least one episode to write"))?;
    if out.exists() {
        return Err(LeRobotError::invalid(
            out,
            "--out",
            "a folder that does not exist yet (a dataset is written whole, never over another)",
        ));
    }
    let d = first.d_q();
    let names: Vec<&str> = first.meta.joints.iter().map(|j| j.name.as_str()).collect();
    let fps_f = 1.0 / first.meta.dt_secs;
    let fps = fps_f.round();
    if !fps.is_finite() || fps < 1.0 || (fps - fps_f).abs() > 1e-6 * fps {
        return Err(LeRobotError::invalid(
            out,
            "dt_secs",
            format!(
                "a control period of a whole number of steps per second (LeRobot's fps), found {} s",
                first.meta.dt_secs
            ),
        ));
    }
    for (i, ep) in episodes.iter().enumerate() {
        let bad = |field: &str, expected: String| {
            Err(LeRobotError::invalid(
                out,
                format!("episode {i}: {field}"),
                expected,
            ))
        };
        let theirs: Vec<&str> = ep.meta.joints.iter().map(|j| j.name.as_str()).collect();
        if theirs != names {
            return bad(
                "joints",
                format!("the joints of episode 0 ({})", names.join(", ")),
            );
        }
        if (ep.meta.dt_secs - first.meta.dt_secs).abs() > 1e-12 {
            return bad(
                "dt_secs",
                format!("{} s like episode 0", first.meta.dt_secs),
            );
        }
        if ep.is_empty() {
            return bad("steps", "at least one step".into());
        }
    }
    let mut summary = ExportSummary {
        episodes: episodes.len(),
        fps: fps as u32,
        ..Default::default()
    };

    // What every episode has in the same shape is written; the rest is noted.
    let all_frames = episodes.iter().all(|e| e.frames.len() == e.len());
    let with_video = !opts.no_video && all_frames;
    if !opts.no_video && !all_frames && episodes.iter().any(|e| !e.frames.is_empty()) {
        summary
            .notes
            .push("not every episode has a frame per step: no video written".into());
    }
    let frame_size = if with_video {
        let rgb = first.frames[0].decode_rgb().map_err(|e| {
            LeRobotError::invalid(
                out,
                "episode 0: frame 0",
                format!("a decodable image ({e})"),
            )
        })?;
        if opts.codec == VideoCodec::Av1 && rgb.width().min(rgb.height()) < video::AV1_MIN_SIDE_PX {
            return Err(LeRobotError::invalid(
                out,
                "frames",
                format!(
                    "at least {0}x{0} pixels for SVT-AV1, found {1}x{2}: export with --codec h264",
                    video::AV1_MIN_SIDE_PX,
                    rgb.width(),
                    rgb.height()
                ),
            ));
        }
        Some((rgb.width(), rgb.height()))
    } else {
        None
    };
    let n_points = first.tracks.as_ref().map(|t| t.n_points);
    let with_tracks = n_points.is_some_and(|n| {
        n > 0
            && episodes.iter().all(|e| {
                e.tracks
                    .as_ref()
                    .is_some_and(|t| t.n_points == n && t.steps() == e.len())
            })
    });
    if n_points.is_some() && !with_tracks {
        summary
            .notes
            .push("tracked points differ between episodes: not written".into());
    }
    let goal_dim = first.meta.goal.as_ref().map(Vec::len);
    let with_goal = goal_dim.is_some_and(|g| {
        g > 0
            && episodes
                .iter()
                .all(|e| e.meta.goal.as_ref().map(Vec::len) == Some(g))
    });

    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let stem = out
        .file_name()
        .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{stem}."))
        .suffix(".tmp")
        .tempdir_in(parent)
        .map_err(LeRobotError::io(parent))?;
    let root = tmp.path();
    for dir in ["meta/episodes/chunk-000", "data/chunk-000"] {
        std::fs::create_dir_all(root.join(dir)).map_err(LeRobotError::io(root.join(dir)))?;
    }

    // Tasks, in order of first appearance.
    let mut tasks: Vec<String> = Vec::new();
    let task_of: Vec<i64> = episodes
        .iter()
        .map(|e| {
            let pos = tasks
                .iter()
                .position(|t| *t == e.meta.task)
                .unwrap_or_else(|| {
                    tasks.push(e.meta.task.clone());
                    tasks.len() - 1
                });
            pos as i64
        })
        .collect();

    // Per-frame data.
    let total: usize = episodes.iter().map(Episode::len).sum();
    summary.frames = total;
    let mut state = Vec::with_capacity(total * d);
    let mut action = Vec::with_capacity(total * d);
    let mut points = Vec::new();
    let mut visible = Vec::new();
    let mut goal = Vec::new();
    let (mut timestamp, mut frame_index, mut episode_index, mut index, mut task_index) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut done, mut success) = (Vec::new(), Vec::new());
    for (e, ep) in episodes.iter().enumerate() {
        for t in 0..ep.len() {
            state.extend(ep.q.row(t).iter().map(|&x| x as f32));
            action.extend(ep.a.row(t).iter().map(|&x| x as f32));
            if with_tracks && let Some(tr) = &ep.tracks {
                points.extend(tr.points_at(t).iter().flatten());
                visible.extend_from_slice(tr.visible_at(t));
            }
            if with_goal && let Some(g) = &ep.meta.goal {
                goal.extend(g.iter().map(|&x| x as f32));
            }
            timestamp.push((t as f64 / fps) as f32);
            frame_index.push(t as i64);
            episode_index.push(e as i64);
            index.push(index.len() as i64);
            task_index.push(task_of[e]);
            let last = t + 1 == ep.len();
            done.push(last);
            success.push(last && ep.meta.success);
        }
    }
    let mut columns: Vec<(&str, ArrayRef)> = vec![
        ("observation.state", f32_lists(state, d)),
        ("action", f32_lists(action, d)),
    ];
    if with_tracks && let Some(n) = n_points {
        columns.push((FEATURE_POINTS, f32_lists(points, 2 * n)));
        columns.push((FEATURE_VISIBLE, bool_lists(visible, n)));
    }
    if with_goal && let Some(g) = goal_dim {
        columns.push((FEATURE_GOAL, f32_lists(goal, g)));
    }
    columns.extend([
        (
            "timestamp",
            Arc::new(Float32Array::from(timestamp)) as ArrayRef,
        ),
        ("frame_index", Arc::new(Int64Array::from(frame_index))),
        ("episode_index", Arc::new(Int64Array::from(episode_index))),
        ("index", Arc::new(Int64Array::from(index))),
        ("task_index", Arc::new(Int64Array::from(task_index))),
        ("next.done", Arc::new(BooleanArray::from(done))),
        ("next.success", Arc::new(BooleanArray::from(success))),
    ]);
    let stats = stats_of(&columns);
    write_parquet(&root.join(DATA_FILE), columns.clone(), None)?;
    summary.features = columns.iter().map(|(n, _)| n.to_string()).collect();

    // Video: every episode's frames, back to back, padded to an even size.
    let mut video_stats = None;
    if let Some((w, h)) = frame_size {
        let dir = root.join(format!("videos/{}/chunk-000", opts.camera_key));
        std::fs::create_dir_all(&dir).map_err(LeRobotError::io(&dir))?;
        let path = dir.join("file-000.mp4");
        let (ew, eh) = (w + w % 2, h + h % 2);
        let mut channel = ChannelStats::default();
        let mut frames = episodes
            .iter()
            .enumerate()
            .flat_map(|(e, ep)| ep.frames.iter().enumerate().map(move |(t, f)| (e, t, f)));
        summary.video_frames = video::encode_rgb(&path, opts.codec, fps, (ew, eh), || {
            let Some((e, t, f)) = frames.next() else {
                return Ok(None);
            };
            let rgb = f.decode_rgb().map_err(|err| {
                LeRobotError::invalid(
                    out,
                    format!("episode {e}: frame {t}"),
                    format!("a decodable image ({err})"),
                )
            })?;
            if (rgb.width(), rgb.height()) != (w, h) {
                return Err(LeRobotError::invalid(
                    out,
                    format!("episode {e}: frame {t}"),
                    format!(
                        "{w}x{h} pixels like episode 0, found {}x{}",
                        rgb.width(),
                        rgb.height()
                    ),
                ));
            }
            let mut padded = vec![0u8; ew as usize * eh as usize * 3];
            for (y, row) in rgb.as_raw().chunks_exact(w as usize * 3).enumerate() {
                let at = y * ew as usize * 3;
                padded[at..at + row.len()].copy_from_slice(row);
            }
            channel.add(&padded);
            Ok(Some(padded))
        })?;
        video_stats = Some(((ew, eh), channel));
    }

    // Episodes metadata.
    let mut ep_cols: Vec<(&str, ArrayRef)> = Vec::new();
    let n = episodes.len();
    let lengths: Vec<i64> = episodes.iter().map(|e| e.len() as i64).collect();
    let starts: Vec<i64> = lengths
        .iter()
        .scan(0i64, |acc, &l| {
            let s = *acc;
            *acc += l;
            Some(s)
        })
        .collect();
    let zeros = || Arc::new(Int64Array::from(vec![0i64; n])) as ArrayRef;
    ep_cols.push((
        "episode_index",
        Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>())),
    ));
    ep_cols.push((
        "tasks",
        string_lists(episodes.iter().map(|e| vec![e.meta.task.clone()])),
    ));
    ep_cols.push(("length", Arc::new(Int64Array::from(lengths.clone()))));
    ep_cols.push(("data/chunk_index", zeros()));
    ep_cols.push(("data/file_index", zeros()));
    ep_cols.push((
        "dataset_from_index",
        Arc::new(Int64Array::from(starts.clone())),
    ));
    let ends: Vec<i64> = starts.iter().zip(&lengths).map(|(s, l)| s + l).collect();
    ep_cols.push(("dataset_to_index", Arc::new(Int64Array::from(ends.clone()))));
    let video_keys: Vec<String> = if video_stats.is_some() {
        vec![
            format!("videos/{}/chunk_index", opts.camera_key),
            format!("videos/{}/file_index", opts.camera_key),
            format!("videos/{}/from_timestamp", opts.camera_key),
            format!("videos/{}/to_timestamp", opts.camera_key),
        ]
    } else {
        Vec::new()
    };
    if let [c, f, from, to] = video_keys.as_slice() {
        ep_cols.push((c, zeros()));
        ep_cols.push((f, zeros()));
        ep_cols.push((
            from,
            Arc::new(Float64Array::from(
                starts.iter().map(|&s| s as f64 / fps).collect::<Vec<_>>(),
            )),
        ));
        ep_cols.push((
            to,
            Arc::new(Float64Array::from(
                ends.iter().map(|&s| s as f64 / fps).collect::<Vec<_>>(),
            )),
        ));
    }
    ep_cols.push(("meta/episodes/chunk_index", zeros()));
    ep_cols.push(("meta/episodes/file_index", zeros()));
    ep_cols.push((
        "kubm/seed",
        Arc::new(UInt64Array::from(
            episodes.iter().map(|e| e.meta.seed).collect::<Vec<_>>(),
        )),
    ));
    ep_cols.push((
        "kubm/split",
        Arc::new(StringArray::from(
            episodes
                .iter()
                .map(|e| e.meta.split.to_string())
                .collect::<Vec<_>>(),
        )),
    ));
    ep_cols.push((
        "kubm/success",
        Arc::new(BooleanArray::from(
            episodes.iter().map(|e| e.meta.success).collect::<Vec<_>>(),
        )),
    ));
    let events: Vec<String> = episodes
        .iter()
        .map(|e| serde_json::to_string(&e.meta.events))
        .collect::<Result<_, _>>()
        .map_err(|e| LeRobotError::invalid(out, "events", format!("serialisable events ({e})")))?;
    ep_cols.push(("kubm/events", Arc::new(StringArray::from(events))));
    write_parquet(&root.join(EPISODES_FILE), ep_cols, None)?;

    // Tasks: a pandas frame indexed by the task text, as LeRobot writes it.
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "kubm", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    write_parquet(
        &root.join("meta/tasks.parquet"),
        vec![
            (
                "task_index",
                Arc::new(Int64Array::from(
                    (0..tasks.len() as i64).collect::<Vec<_>>(),
                )),
            ),
            ("task", Arc::new(StringArray::from(tasks.clone()))),
        ],
        Some(pandas.to_string()),
    )?;

    // info.json, stats.json and kubm.json.
    let mut features = serde_json::Map::new();
    let vector = |dtype: &str, width: usize, names: Value| json!({"dtype": dtype, "shape": [width], "names": names, "fps": fps});
    features.insert(
        "observation.state".into(),
        vector("float32", d, json!(names)),
    );
    features.insert("action".into(), vector("float32", d, json!(names)));
    if with_tracks && let Some(n) = n_points {
        let point_names: Vec<String> = (0..n)
            .flat_map(|k| [format!("p{k}_x"), format!("p{k}_y")])
            .collect();
        features.insert(
            FEATURE_POINTS.into(),
            vector("float32", 2 * n, json!(point_names)),
        );
        features.insert(FEATURE_VISIBLE.into(), vector("bool", n, Value::Null));
    }
    if with_goal && let Some(g) = goal_dim {
        features.insert(FEATURE_GOAL.into(), vector("float32", g, Value::Null));
    }
    if let Some(((w, h), _)) = &video_stats {
        features.insert(
            opts.camera_key.clone(),
            json!({
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": opts.codec.name(),
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false
                }
            }),
        );
    }
    for (key, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
        ("next.done", "bool"),
        ("next.success", "bool"),
    ] {
        features.insert(key.into(), vector(dtype, 1, Value::Null));
    }
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": first.meta.robot,
        "total_episodes": n,
        "total_frames": total,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps as u32,
        "splits": splits(episodes),
        "data_path": DATA_PATH,
        "video_path": if video_stats.is_some() { json!(VIDEO_PATH) } else { Value::Null },
        "features": features,
    });
    let mut stats = stats;
    if let Some((_, channel)) = &video_stats {
        stats.insert(opts.camera_key.clone(), channel.json());
    }
    let kubm = KubmMeta {
        robot: first.meta.robot.clone(),
        joints: first.meta.joints.clone(),
        camera: first.meta.camera.clone(),
    };
    for (name, value) in [
        ("meta/info.json", info),
        ("meta/stats.json", Value::Object(stats)),
        (
            KUBM_META,
            serde_json::to_value(&kubm).unwrap_or(Value::Null),
        ),
    ] {
        let path = root.join(name);
        let text = serde_json::to_string_pretty(&value)
            .map_err(|e| LeRobotError::invalid(&path, name, format!("JSON ({e})")))?;
        std::fs::write(&path, text + "\n").map_err(LeRobotError::io(&path))?;
    }
    if first
        .meta
        .joints
        .iter()
        .any(|j| j.lower.is_some() || j.upper.is_some())
    {
        summary.notes.push(format!(
            "joint limits and camera intrinsics are in {KUBM_META} (LeRobot has no field for them)"
        ));
    }

    let kept = tmp.keep();
    std::fs::rename(&kept, out).map_err(|cause| {
        let _ = std::fs::remove_dir_all(&kept);
        LeRobotError::Io {
            path: out.to_path_buf(),
            cause,
        }
    })?;
    Ok(summary)
}

/// `splits` of info.json: each split's episodes as one range where they are
/// contiguous; otherwise everything is `train` (each episode's own split is
/// in `kubm/split`).
fn splits(episodes: &[Episode]) -> Value {
    let mut ranges: Vec<(Split, usize, usize)> = Vec::new();
    for (i, e) in episodes.iter().enumerate() {
        match ranges.last_mut() {
            Some((s, _, end)) if *s == e.meta.split => *end = i + 1,
            _ => ranges.push((e.meta.split, i, i + 1)),
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    if ranges.iter().all(|(s, _, _)| seen.insert(s.to_string())) {
        let map: serde_json::Map<String, Value> = ranges
            .into_iter()
            .map(|(s, a, b)| (s.to_string(), json!(format!("{a}:{b}"))))
            .collect();
        Value::Object(map)
    } else {
        json!({"train": format!("0:{}", episodes.len())})
    }
}

fn f32_lists(values: Vec<f32>, width: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Arc::new(FixedSizeListArray::new(
        item,
        width as i32,
        Arc::new(Float32Array::from(values)),
        None,
    ))
}

fn bool_lists(values: Vec<bool>, width: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Boolean, true));
    Arc::new(FixedSizeListArray::new(
        item,
        width as i32,
        Arc::new(BooleanArray::from(values)),
        None,
    ))
}

fn string_lists(rows: impl Iterator<Item = Vec<String>>) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for v in r {
            b.values().append_value(v);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

fn write_parquet(
    path: &Path,
    columns: Vec<(&str, ArrayRef)>,
    pandas: Option<String>,
) -> Result<(), LeRobotError> {
    // pandas reads its metadata from the Arrow schema stored in the file.
    let metadata: std::collections::HashMap<String, String> = pandas
        .into_iter()
        .map(|p| ("pandas".to_string(), p))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(
        columns
            .iter()
            .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
            .collect::<Vec<_>>(),
        metadata,
    ));
    let batch = RecordBatch::try_new(
        schema.clone(),
        columns.into_iter().map(|(_, a)| a).collect(),
    )
    .map_err(|e| LeRobotError::Parquet {
        path: path.to_path_buf(),
        cause: e.into(),
    })?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let file = File::create(path).map_err(LeRobotError::io(path))?;
    let mut w =
        ArrowWriter::try_new(file, schema, Some(props)).map_err(LeRobotError::parquet(path))?;
    w.write(&batch).map_err(LeRobotError::parquet(path))?;
    w.close().map_err(LeRobotError::parquet(path))?;
    Ok(())
}

/// `stats.json` entries of the numeric columns: min, max, mean, std, count
/// and the quantiles LeRobot's v3.0 statistics carry.
fn stats_of(columns: &[(&str, ArrayRef)]) -> serde_json::Map<String, Value> {
    let mut out = serde_json::Map::new();
    for (name, array) in columns {
        let (width, values): (usize, Vec<f64>) = match array.data_type() {
            DataType::FixedSizeList(_, w) => {
                let list = array
                    .as_any()
                    .downcast_ref::<FixedSizeListArray>()
                    .map(|l| l.values().clone());
                match list.as_ref().map(|v| flat(v.as_ref())) {
                    Some(Some(v)) => (*w as usize, v),
                    _ => continue,
                }
            }
            _ => match flat(array.as_ref()) {
                Some(v) => (1, v),
                None => continue,
            },
        };
        out.insert((*name).to_string(), vector_stats(&values, width));
    }
    out
}

fn flat(array: &dyn arrow_array::Array) -> Option<Vec<f64>> {
    let any = array.as_any();
    if let Some(a) = any.downcast_ref::<Float32Array>() {
        Some(a.values().iter().map(|&v| f64::from(v)).collect())
    } else if let Some(a) = any.downcast_ref::<Int64Array>() {
        Some(a.values().iter().map(|&v| v as f64).collect())
    } else {
        any.downcast_ref::<BooleanArray>().map(|a| {
            a.iter()
                .map(|b| f64::from(u8::from(b == Some(true))))
                .collect()
        })
    }
}

fn vector_stats(values: &[f64], width: usize) -> Value {
    let rows = values.len() / width.max(1);
    let mut stat: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for k in 0..width {
        let mut col: Vec<f64> = (0..rows).map(|r| values[r * width + k]).collect();
        let n = col.len().max(1) as f64;
        let mean = col.iter().sum::<f64>() / n;
        let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        col.sort_by(f64::total_cmp);
        let q = |p: f64| {
            col.get(((col.len().saturating_sub(1)) as f64 * p).round() as usize)
                .copied()
                .unwrap_or(0.0)
        };
        for (key, v) in [
            ("min", col.first().copied().unwrap_or(0.0)),
            ("max", col.last().copied().unwrap_or(0.0)),
            ("mean", mean),
            ("std", var.sqrt()),
            ("q01", q(0.01)),
            ("q10", q(0.10)),
            ("q50", q(0.50)),
            ("q90", q(0.90)),
            ("q99", q(0.99)),
        ] {
            stat.entry(key).or_default().push(v);
        }
    }
    let mut obj: serde_json::Map<String, Value> = stat
        .into_iter()
        .map(|(k, v)| (k.to_string(), json!(v)))
        .collect();
    obj.insert("count".into(), json!([rows]));
    Value::Object(obj)
}

/// Per-channel statistics of RGB frames, in [0, 1], shaped (3, 1, 1) as LeRobot's are.
#[derive(Default)]
struct ChannelStats {
    sum: [f64; 3],
    sum_sq: [f64; 3],
    min: [u8; 3],
    max: [u8; 3],
    pixels: u64,
    frames: u64,
}

impl ChannelStats {
    fn add(&mut self, rgb: &[u8]) {
        if self.frames == 0 {
            self.min = [255; 3];
        }
        for px in rgb.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                self.sum[c] += f64::from(v);
                self.sum_sq[c] += f64::from(v) * f64::from(v);
                self.min[c] = self.min[c].min(v);
                self.max[c] = self.max[c].max(v);
            }
        }
        self.pixels += (rgb.len() / 3) as u64;
        self.frames += 1;
    }

    fn json(&self) -> Value {
        let n = self.pixels.max(1) as f64;
        let per = |f: &dyn Fn(usize) -> f64| -> Value {
            json!((0..3).map(|c| vec![vec![f(c)]]).collect::<Vec<_>>())
        };
        json!({
            "min": per(&|c| f64::from(self.min[c]) / 255.0),
            "max": per(&|c| f64::from(self.max[c]) / 255.0),
            "mean": per(&|c| self.sum[c] / n / 255.0),
            "std": per(&|c| ((self.sum_sq[c] / n - (self.sum[c] / n).powi(2)).max(0.0)).sqrt() / 255.0),
            "count": [self.frames],
        })
    }
}
